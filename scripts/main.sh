#!/usr/bin/env bash
# The main job end to end on a small default: record a few expert demos, train peract3d briefly with
# lerobot-train, evaluate it with lerobot-eval in the same world. Sizes can be raised with the env vars below.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MUJOCO_GL="${MUJOCO_GL:-egl}" HF_HUB_OFFLINE=1
EPISODES="${EPISODES:-2}" STEPS="${STEPS:-30}" EVAL_EPISODES="${EVAL_EPISODES:-2}"
DATA=data/demo TRAIN=outputs/demo_train EVAL=outputs/demo_eval
rm -rf "$DATA" "$TRAIN" "$EVAL"

echo "== 1/3 record $EPISODES expert demos"
.venv/bin/python -m conversion.record --repo-id local/demo --root "$DATA" --episodes "$EPISODES" \
  --condition open_drawer --drawer cycle --seed 0 --frames keyframes --every 10

echo "== 2/3 train peract3d (the masked-reconstruction row's config) for $STEPS steps"
.venv/bin/lerobot-train --config_path=configs/masked_reconstruction.json --dataset.repo_id=local/demo \
  --dataset.root="$DATA" --steps="$STEPS" --batch_size=4 --log_freq=10 --save_freq="$STEPS" --output_dir="$TRAIN"

echo "== 3/3 evaluate on $EVAL_EPISODES episodes"
.venv/bin/lerobot-eval --policy.path="$TRAIN/checkpoints/last/pretrained_model" --env.type=robosuite_drawer \
  --env.task=open_drawer --eval.n_episodes="$EVAL_EPISODES" --eval.batch_size=1 --policy.device=cpu \
  --output_dir="$EVAL"
.venv/bin/python - "$EVAL/eval_info.json" <<'PY'
import json, sys
info = json.load(open(sys.argv[1]))
print("pc_success:", info.get("overall", info).get("pc_success"))
PY
echo "That figure is a smoke test: $STEPS training steps on $EPISODES demos check that recording, training and"
echo "evaluation run end to end; so few steps do not open a drawer (expect 0). One Table I cell needs the full recipe:"
echo "  python -m conversion.record --repo-id local/open_drawer --root data/open_drawer_cycle_keyframes --episodes 10 --drawer cycle --seed 0 --frames keyframes --every 10"
echo "  lerobot-train --config_path=configs/masked_reconstruction.json   # 2500 steps, about 35 min on one core"
echo "  python -m lerobot_peract3d.checkpoint_average outputs/train/masked_reconstruction   # the mean of steps 1500-2500"
echo "  lerobot-eval --policy.path=outputs/train/masked_reconstruction/checkpoints/average_001500-002500/pretrained_model --env.type=robosuite_drawer --env.task=open_drawer --eval.n_episodes=25 --eval.batch_size=1 --policy.device=cpu"
echo "or the whole table: python -m benchmarks.table1 --budget 1 (about 2 h on 2 cores). See README.md, Results."
