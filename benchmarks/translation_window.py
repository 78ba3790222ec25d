"""Which translation does select_action return? The argmax voxel against the windowed mean, offline.

    python -m benchmarks.translation_window <pretrained_model ...>                # validation demos 1000-1019
    python -m benchmarks.translation_window <pretrained_model ...> --sets second  # demos 1020-1039
    python -m benchmarks.translation_window <pretrained_model ...> --sets first second --radii 0 6  # all 40

For each checkpoint and each `--radii` r (cm; 0 = the argmax voxel's centre, PerAct's rule), scores select_action
with translation_window_cm = r on the recorded validation demos' keyframe rows (benchmarks.generalization's
scoring: the observations evaluation sees, against the next keyframe) and prints the errors side by side, over all
keyframes and at the pre-grasp and grasp, and the pre-grasp error split along the cabinet's axes (the drawer's
axis, the handle bar, vertical: median |component|). The checkpoint's other inference settings (inference_shifts,
inference_patches) are its own. Several `--sets` are scored as one pool of demos. The second set is recorded the
first time it is asked for (random drawers, as the first); neither set shares a seed with the training demos (0-9)
or the evaluation seeds (from 100000).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from benchmarks.common import (
    SECOND_VALIDATION_DATA, SECOND_VALIDATION_SEED, VALIDATION_DATA, VALIDATION_DEMOS, VALIDATION_SEED, load_policy,
    record_demos,
)
from benchmarks.generalization import score, scoring_sets, summarize

SETS = {"first": (VALIDATION_DATA, VALIDATION_SEED), "second": (SECOND_VALIDATION_DATA, SECOND_VALIDATION_SEED)}
COLUMNS = ("all", "pregrasp", "grasp")
AXES = ("drawer axis", "bar", "vertical")


def cabinet_axes(seed: int) -> np.ndarray:
    """(3, 3) rows: the drawer's out axis (the cabinet body's x), the handle bar's axis and up, for an episode seed
    (the pose depends on the seed alone)."""
    from lerobot_peract3d.sim.drawer.world import draw_episode

    yaw = draw_episode(seed).body_yaw()
    out, up = np.array([np.cos(yaw), np.sin(yaw), 0.0]), np.array([0.0, 0.0, 1.0])
    return np.stack([out, np.cross(up, out), up])


def pregrasp_by_axis(errors: list[dict], rows: list[dict]) -> list[float]:
    """Median |pre-grasp error| (cm) along AXES, from `score`'s errors of `rows` (same order): where along the 14 cm
    bar to stand is what a ridge leaves open."""
    comps = [cabinet_axes(int(np.asarray(r["episode.seed"]).reshape(-1)[0]))
             @ (e["position"] - r["action"][:3].numpy()) for e, r in zip(errors, rows) if e["step"] == 0]
    return [float(x) for x in np.median(np.abs(np.array(comps)), axis=0) * 100]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.translation_window", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoints", nargs="+", type=Path, help="pretrained_model folders")
    ap.add_argument("--radii", nargs="+", type=float, default=[0, 2, 3, 4, 6, 8, 12], help="windows, cm")
    ap.add_argument("--sets", nargs="+", default=["first"], choices=list(SETS), help="which validation demos")
    ap.add_argument("--train-data", type=Path, default=Path("data/open_drawer_cycle_keyframes"),
                    help="the checkpoints' training demos (for each prediction's distance to a training target)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    from conversion.reader import open_dataset

    train_ds = open_dataset("local/train", args.train_data)
    rows, steps = [], []
    for name in args.sets:
        root, seed = SETS[name]
        record_demos(root, f"local/validation_{name}", seed, VALIDATION_DEMOS)
        _, _, set_rows, set_steps, targets = scoring_sets(train_ds, open_dataset(f"local/validation_{name}", root))
        rows, steps = rows + set_rows, steps + set_steps
    results = {}
    lines = ["| checkpoint | window (cm) | " + " | ".join(f"{c} median (cm) | {c} mean (cm)" for c in COLUMNS)
             + " | all within 2 cm | " + " | ".join(f"pregrasp, {a} (median abs)" for a in AXES) + " |",
             "|---|---|" + "---|---|" * len(COLUMNS) + "---|" * (1 + len(AXES))]
    for checkpoint in args.checkpoints:
        policy = load_policy(checkpoint)
        # .../<run>/<row>/train/checkpoints/<step>/pretrained_model -> "<run>/<row> @ <step>"
        name = f"{checkpoint.parents[3]} @ {checkpoint.parts[-2]}" if len(checkpoint.parts) >= 5 else str(checkpoint)
        for r in args.radii:
            policy.config.translation_window_cm = r
            errors = score(policy, rows, steps, targets)
            res = summarize(errors)
            res["pregrasp_by_axis_cm_median"] = dict(zip(AXES, pregrasp_by_axis(errors, rows)))
            results.setdefault(str(checkpoint), {})[f"{r:g}"] = res
            cells = [res["all"] if c == "all" else res["per_step"][c] for c in COLUMNS]
            errors = " | ".join(f"{s['position_cm_median']:.2f} | {s['position_cm_mean']:.2f}" for s in cells)
            by_axis = " | ".join(f"{v:.2f}" for v in res["pregrasp_by_axis_cm_median"].values())
            lines.append(f"| {name} | {r:g} | {errors} | {res['all']['within_2cm']:.0%} | {by_axis} |")
            print(lines[-1], flush=True)
    demos = ", ".join(f"{SETS[n][0]} (seeds {SETS[n][1]}-{SETS[n][1] + VALIDATION_DEMOS - 1})" for n in args.sets)
    print(f"\nvalidation demos: {demos}, {len(rows)} keyframe rows\n")
    print("\n".join(lines))
    if args.json:
        args.json.write_text(json.dumps({"sets": {n: {"data": str(SETS[n][0]), "first_seed": SETS[n][1]}
                                                  for n in args.sets},
                                         "radii_cm": args.radii, "results": results}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
