"""Where a policy's episodes go wrong: its keyframe actions against the expert's, step by step, in any world.

    python -m benchmarks.keyframe_errors --checkpoint <run>/checkpoints/last/pretrained_model \\
        --episodes 5 [--conditions open_drawer small_body] [--seed-offset 100000] [--out errors.json]
    python -m benchmarks.keyframe_errors --world libero --checkpoint <pretrained_model> \\
        --tasks open_the_middle_drawer_of_the_cabinet --episodes 10 --seed 1000

Drawer: each condition's episodes are the eval seeds lerobot-eval uses (seed offset + seed + i). LIBERO: each
task's episodes are fresh placements from seed `--seed` on (validation placements by default, never the benchmark's
fixed initial states), run in the benchmark's protocol (sim/libero/env.py). For each episode the expert first
solves it without rendering; then the policy acts in the keyframe env from the same start. At each step the
policy's action is compared with the expert's keyframe of that index: position error (cm), rotation error (deg,
up to the gripper's half-turn symmetry), gripper command. The first step off by more than 2 cm or 10 deg, or with
the wrong gripper, names the failure by the expert's keyframe (e.g. "step 1 (grasp): position"). After a
deviation the expert's later keyframes no longer describe the scene, so only the steps up to the first failure
are summarized. Each step also records the scene's fixture joints after its motion (`World.fixture_joints`:
drawers, knobs, doors), and each episode where the policy and the expert left them: what the task's goal reads.

`--closed-fingers-at M` is a diagnostic, not a fix: the policy is shown a closed gripper's fingers at M metres
each (the round training handle stops them at 0.0094) whatever they grip, to tell whether it reads "grasped"
from the finger width. The scene and its physics are unchanged.

`--policy-field KEY=VALUE` changes one of `select_action`'s decoding fields of the loaded checkpoint (as
lerobot-eval's `--policy.KEY=VALUE` would), e.g. `translation_window_cm=0` (the most likely voxel's centre) or
`inference_shifts=1` (one pass): how much of an error is the decoding's, on the same episodes.
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from benchmarks.common import INFERENCE_FIELDS, config_fields
from lerobot_peract3d import schema
from lerobot_peract3d.gripper_symmetry import nearest_mirror

POSITION_TOLERANCE_CM = 2.0
ROTATION_TOLERANCE_DEG = 10.0


def step_errors(action: np.ndarray, expert: np.ndarray) -> dict:
    """One policy action against the expert's keyframe action (both 9-D). The height error is signed (world z,
    up > 0), so a policy that sends the hand to a training drawer's height shows which way it went."""
    want = Rotation.from_quat(expert[3:7])
    got = nearest_mirror(Rotation.from_quat(action[3:7]), want)
    return {"position_cm": float(np.linalg.norm(action[:3] - expert[:3]) * 100),
            "height_cm": float((action[2] - expert[2]) * 100),
            "rotation_deg": float(np.degrees((got * want.inv()).magnitude())),
            "gripper_ok": bool((action[7] >= 0.5) == (expert[7] >= 0.5))}


def first_failure(steps: list[dict], names: Sequence[str]) -> str | None:
    for i, e in enumerate(steps):
        what = [k for k, bad in (("position", e["position_cm"] > POSITION_TOLERANCE_CM),
                                 ("rotation", e["rotation_deg"] > ROTATION_TOLERANCE_DEG),
                                 ("gripper", not e["gripper_ok"])) if bad]
        if what:
            return f"step {i} ({names[i] if i < len(names) else 'extra'}): {'+'.join(what)}"
    return None


def with_closed_fingers_at(obs: dict, finger_m: float | None) -> dict:
    """The env's observation with a closed gripper's fingers reported at +-finger_m (None: as observed)."""
    state = obs["agent_pos"]
    if finger_m is None or state[schema.STATE_SLICES["gripper_open"]][0] >= 0.5:
        return obs
    state = state.copy()
    state[schema.STATE_SLICES["fingers"]] = (finger_m, -finger_m)
    return {**obs, "agent_pos": state}


def run_episode(env, expert_of, policy, pre, post, seed: int, env_pre, closed_fingers_at: float | None = None
                ) -> dict:
    """One episode of a keyframe env; `expert_of(episode)` is the world's scripted expert for it."""
    from lerobot.envs.utils import preprocess_observation

    from lerobot_peract3d.sim.demo import record_demo

    obs, info = env.reset(seed=seed)
    demo = record_demo(env.world, env.world.episode, expert_of(env.world.episode))
    expert = demo.keyframe_actions()  # (K, 9)
    expert_joints = env.world.fixture_joints()  # where the expert left the drawers, knobs and doors
    obs, info = env.reset(seed=seed)
    drawn = {k: v for k, v in info.items() if k not in ("task", "is_success")}  # what reset says of the episode
    steps, success = [], False
    for k in range(env.max_keyframes):
        batch = preprocess_observation(with_closed_fingers_at(obs, closed_fingers_at))
        batch["task"] = [env.task_description]
        batch = env_pre(batch)  # the env's processors, as lerobot-eval runs them
        policy.reset()
        with torch.inference_mode():
            action = post(policy.select_action(pre(batch))).numpy().reshape(-1)
        obs, _, terminated, truncated, info = env.step(action)
        if k < len(expert):  # the scene's fixture joints after this keyframe's motion
            steps.append({**step_errors(action, expert[k]), "action": action.tolist(), "expert": expert[k].tolist(),
                          "fixture_joints": env.world.fixture_joints()})
        success = bool(info["is_success"])  # LIBERO: within the suite's control-step limit
        if terminated or truncated:
            break
    names = demo.keyframe_names()
    failure = None if success else (first_failure(steps, names) or "no step off tolerance: the task was not done")
    ended = {k: info[k] for k in ("control_steps", "success_step", "success_after_limit") if k in info}
    return {"seed": seed, **drawn, "success": bool(success), "expert_success": bool(demo.success),
            "failure": failure, "expert_keyframes": names, "steps": steps, "fixture_joints": env.world.fixture_joints(),
            "expert_fixture_joints": expert_joints, **ended}


def drawer_groups(args):
    """(condition, its keyframe env, its expert) for each --conditions."""
    from lerobot_peract3d.sim.drawer.env import DrawerKeyframeEnv
    from lerobot_peract3d.sim.drawer.expert import plan

    offset = schema.EVAL_SEED_OFFSET if args.seed_offset is None else args.seed_offset
    for condition in args.conditions:
        yield condition, DrawerKeyframeEnv(condition=condition, seed_offset=offset), lambda episode: plan


def libero_groups(args):
    """(task, its keyframe env on fresh placements, its expert) for each --tasks of --suite."""
    from lerobot_peract3d.sim.libero.env import LiberoKeyframeEnv
    from lerobot_peract3d.sim.libero.experts import EXPERTS

    for name in args.tasks:
        if name not in EXPERTS:
            raise SystemExit(f"no expert for task {name!r}; experts exist for {sorted(EXPERTS)}")
        env = LiberoKeyframeEnv(suite=args.suite, task=name, init_states=False, seed_offset=args.seed_offset or 0)
        yield name, env, lambda episode, name=name: EXPERTS[name]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.keyframe_errors", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", type=Path, required=True, help="a pretrained_model folder")
    ap.add_argument("--world", choices=("drawer", "libero"), default="drawer")
    ap.add_argument("--episodes", type=int, default=5, help="episodes a condition or task")
    ap.add_argument("--conditions", nargs="+", default=list(schema.CONDITIONS), choices=list(schema.CONDITIONS),
                    help="drawer: the Table I conditions")
    ap.add_argument("--suite", default="libero_goal", help="libero: the suite")
    ap.add_argument("--tasks", nargs="+", default=["all"], help="libero: task names or indices of the suite, or all")
    ap.add_argument("--seed", type=int, default=1000,
                    help="lerobot-eval's --seed (drawer: table1 evaluates from 1000; libero: the first placement)")
    ap.add_argument("--seed-offset", type=int, default=None,
                    help=f"added to every seed (default: drawer {schema.EVAL_SEED_OFFSET}, as lerobot-eval; libero 0)")
    ap.add_argument("--out", type=Path, default=None, help="write every episode's errors here as JSON")
    ap.add_argument("--policy-field", action="append", default=[], metavar="KEY=VALUE",
                    help=f"set a decoding field of the checkpoint's config for this run, one of {INFERENCE_FIELDS}")
    ap.add_argument("--closed-fingers-at", type=float, default=None, metavar="M",
                    help="diagnostic: show the policy a closed gripper's fingers at +-M metres (see above)")
    args = ap.parse_args(argv)

    if args.world == "libero":
        from lerobot_peract3d.sim.libero.env_config import suite_tasks

        names = suite_tasks(args.suite)
        args.tasks = names if args.tasks == ["all"] else [names[int(t)] if t.isdigit() else t for t in args.tasks]

    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_peract3d.modeling_peract3d import PerAct3DPolicy
    from lerobot_peract3d.sim.env_config import rgbd_env_processors

    policy = PerAct3DPolicy.from_pretrained(args.checkpoint)
    policy.eval()
    try:
        decoding = config_fields(policy.config, args.policy_field, "--policy-field", INFERENCE_FIELDS)
    except ValueError as err:
        ap.error(str(err))
    for key, value in decoding.items():
        setattr(policy.config, key, value)
        print(f"{key} = {value} (--policy-field)")
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(args.checkpoint))
    env_pre, _ = rgbd_env_processors()  # what lerobot-eval runs before the policy's processors, in every world
    report = {}
    print(f"| {'condition' if args.world == 'drawer' else 'task'} | success | first failure (count) | "
          "mean position error at step 0 / 1 (cm) |")
    print("|---|---|---|---|")
    for group, env, expert_of in (drawer_groups if args.world == "drawer" else libero_groups)(args):
        try:
            episodes = [run_episode(env, expert_of, policy, pre, post, args.seed + i, env_pre,
                                    args.closed_fingers_at) for i in range(args.episodes)]
        finally:
            env.close()
        report[group] = episodes
        failures = Counter(e["failure"] for e in episodes if e["failure"])
        first = [np.mean([e["steps"][k]["position_cm"] for e in episodes if len(e["steps"]) > k] or [np.nan])
                 for k in (0, 1)]
        print(f"| {group} | {sum(e['success'] for e in episodes)}/{len(episodes)} | "
              f"{'; '.join(f'{f} ({n})' for f, n in failures.most_common()) or '-'} | "
              f"{first[0]:.1f} / {first[1]:.1f} |", flush=True)
    if args.out:
        args.out.write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
