"""peract3d on real RLBench demos, offline: leave one demo out, train on the rest, score the held-out demo's
keyframes. Closed-loop RLBench needs CoppeliaSim, which this machine cannot run: this measures the keyframe
predictions only.

    python -m benchmarks.rlbench_loo --src ../shared/data/rlbench/open_drawer/all_variations/episodes \\
        [--rows none full masked] [--steps 600] [--folds 0 1 2] [--jobs 2] [--out outputs/rlbench_loo]

For each fold (held-out episode) it imports the other episodes with `conversion.rlbench --frames keyframes
--every 10` (PerAct's replay) and the held-out one, trains each row (configs/rlbench_open_drawer.json with
--policy.reconstruction=<row>) with stock `lerobot-train`, `--jobs` trainings at a time on one thread each, and
scores the held-out rows evaluation would observe (the first frame and each keyframe but the last) against the
next keyframe: translation error (cm), rotation error (deg, the gripper's half-turn allowed), gripper state.
Finished trainings are reused. Prints one table per row and fold, and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from benchmarks.common import ROW_NAMES

CONFIG = "configs/rlbench_open_drawer.json"


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.rlbench_loo", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--src", type=Path, default=Path("../shared/data/rlbench/open_drawer/all_variations/episodes"))
    ap.add_argument("--rows", nargs="+", choices=list(ROW_NAMES), default=list(ROW_NAMES))
    ap.add_argument("--folds", type=int, nargs="+", default=None, help="held-out episode numbers (default: all)")
    ap.add_argument("--train-demos", type=int, default=None,
                    help="train on this many of the other demos (default all): fold k takes episodes k+1, k+2, ... "
                         "(mod the count), for the curve over training demos")
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--jobs", type=int, default=2, help="trainings at once, one thread each")
    ap.add_argument("--out", type=Path, default=Path("outputs/rlbench_loo"))
    return ap.parse_args(argv)


def import_fold(src: Path, out: Path, episodes: list[int], name: str) -> Path:
    from benchmarks.common import record_once

    root = out / "data" / name
    record_once(root, [sys.executable, "-m", "conversion.rlbench", "--src", str(src), "--repo-id", f"local/{name}",
                       "--episodes", *map(str, episodes), "--frames", "keyframes", "--every", "10"],
                out / "logs" / f"import_{name}.log")
    return root


def train(data: Path, row: str, run_dir: Path, args: argparse.Namespace, slots: threading.Semaphore) -> tuple[Path, float]:
    from benchmarks.common import run, train_command

    ckpt = run_dir / "checkpoints" / "last" / "pretrained_model"
    if (ckpt / "model.safetensors").is_file():
        return ckpt, float("nan")
    start = time.perf_counter()
    run(train_command(CONFIG, data, run_dir, args.steps, repo_id=f"local/{data.name}", seed=args.seed,
                      policy_args=[f"reconstruction={row}"],
                      extra=[f"--batch_size={args.batch_size}", "--log_freq=50"]),
        run_dir.with_suffix(".log"), threads=1, slots=slots)
    return ckpt, time.perf_counter() - start


def score_fold(ckpt: Path, train_root: Path, test_root: Path) -> list[dict]:
    """Per held-out keyframe: errors of select_action against the next keyframe. The demos are read in the depth
    unit the policy was trained on (what LeRobot's reader gave lerobot-train), as its config records."""
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from benchmarks.common import keyframe_rows, load_policy
    from benchmarks.generalization import score, training_targets

    torch.set_num_threads(1)
    policy = load_policy(ckpt)
    unit = policy.config.depth_unit
    train_ds = LeRobotDataset("local/train", root=train_root, depth_output_unit=unit)
    test_ds = LeRobotDataset("local/test", root=test_root, depth_output_unit=unit)
    rows = keyframe_rows(test_ds)
    items = [test_ds[i] for i, _ in rows]
    errors = score(policy, items, [k for _, k in rows], training_targets(train_ds, per_task=False))
    return [{"keyframe": e["step"] + 1, "translation_cm": e["position_cm"], "rotation_deg": e["rotation_deg"],
             "gripper_ok": bool(e["gripper_ok"]), "to_training_cm": e["to_training_cm"],
             "error_xyz_cm": [round(float(x), 2) for x in (e["position"] - item["action"][:3].numpy()) * 100]}
            for e, item in zip(errors, items)]


def table(results: list[dict]) -> str:
    lines = ["| row | held-out episode | keyframe | translation cm | error x, y, z cm | rotation deg | gripper ok | "
             "to nearest training target cm |", "|---|---|---|---|---|---|---|---|"]
    for r in results:
        for e in r["keyframes"]:
            xyz = ", ".join(f"{x:+.1f}" for x in e["error_xyz_cm"])
            lines.append(f"| {ROW_NAMES[r['row']]} | {r['fold']} | {e['keyframe']} | {e['translation_cm']:.2f} | {xyz} | "
                         f"{e['rotation_deg']:.1f} | {'yes' if e['gripper_ok'] else 'no'} | {e['to_training_cm']:.2f} |")
    lines += ["", "| row | median translation cm | max translation cm | median rotation deg | max rotation deg | "
              "gripper | keyframes < 2 cm and < 10 deg |", "|---|---|---|---|---|---|---|"]
    for row in dict.fromkeys(r["row"] for r in results):
        es = [e for r in results if r["row"] == row for e in r["keyframes"]]
        t, rot = np.array([e["translation_cm"] for e in es]), np.array([e["rotation_deg"] for e in es])
        ok = sum(e["translation_cm"] < 2 and e["rotation_deg"] < 10 for e in es)
        lines.append(f"| {ROW_NAMES[row]} | {np.median(t):.2f} | {t.max():.2f} | {np.median(rot):.1f} | {rot.max():.1f} | "
                     f"{np.mean([e['gripper_ok'] for e in es]) * 100:.0f} % | {ok} / {len(es)} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    from conversion.rlbench_format import find_episodes

    args = parse_args(argv)
    episodes = sorted({s.index for s in find_episodes(args.src)})
    folds = args.folds if args.folds is not None else episodes
    args.out.mkdir(parents=True, exist_ok=True)
    data = {}
    train_of = {}
    for fold in folds:
        pos = episodes.index(fold)
        rest = [episodes[(pos + i) % len(episodes)] for i in range(1, len(episodes))][: args.train_demos]
        name = f"rlbench_train_{'_'.join(map(str, sorted(rest)))}"
        train_of[fold] = sorted(rest)
        data[fold] = (import_fold(args.src, args.out, sorted(rest), name),
                      import_fold(args.src, args.out, [fold], f"rlbench_episode_{fold}"))
    slots = threading.Semaphore(args.jobs)
    jobs = [(fold, row) for fold in folds for row in args.rows]
    run_name = {j: f"{j[1]}_on_{'_'.join(map(str, train_of[j[0]]))}" for j in jobs}
    with ThreadPoolExecutor(max_workers=len(jobs)) as pool:
        trained = dict(zip(jobs, pool.map(lambda j: train(data[j[0]][0], j[1], args.out / "runs" / run_name[j],
                                                          args, slots), jobs)))
    results = []
    for fold, row in jobs:
        ckpt, seconds = trained[(fold, row)]
        results.append({"row": row, "fold": fold, "train_episodes": train_of[fold],
                        "steps": args.steps, "train_seconds": round(seconds, 1),
                        "keyframes": score_fold(ckpt, *data[fold])})
        (args.out / "rlbench_loo.json").write_text(json.dumps(results, indent=2))
    print(table(results))
    (args.out / "rlbench_loo.md").write_text(table(results) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
