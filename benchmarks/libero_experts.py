"""LIBERO-Goal's scripted experts: success over fresh placements, control steps and keyframes per demo, and the
success of replaying only the demo's keyframe actions (what the policy's action space can do).

    python -m benchmarks.libero_experts                              # all 10 tasks, placements from seeds 0-49
    python -m benchmarks.libero_experts --tasks 3 5 --placements 10 --first-seed 1000 --json out.json

Placements are fresh draws of LIBERO's own sampler (seeded), never the benchmark's fixed initial states: those
are for evaluation only. Each row: successes / placements, control steps after LIBERO's 10 settling steps (median,
max; LIBERO-Goal allows 300), keyframes per demo (PerAct's rule, `record_demo`), keyframe-replay successes,
wall time.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from lerobot_peract3d.sim.demo import record_demo
from lerobot_peract3d.sim.keyframe_env import execute_keyframe
from lerobot_peract3d.sim.libero.experts import EXPERTS
from lerobot_peract3d.sim.libero.world import LiberoEpisode, LiberoWorld


def replay_keyframes(world, demo, actions: np.ndarray | None = None) -> tuple[bool, int]:
    """Reset the demo's episode and send only its keyframe actions (or `actions` (K, 9) in their place), in any
    world; (success, control steps)."""
    world.reset_episode(demo.episode)
    gripper_open = True
    for action in demo.keyframe_actions() if actions is None else actions:
        gripper_open = execute_keyframe(world, action, gripper_open)
    return world.success(), world.control_steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", nargs="+", default=["all"], help="task indices of the suite, or 'all'")
    ap.add_argument("--placements", type=int, default=50)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--suite", default="libero_goal")
    ap.add_argument("--no-replay", action="store_true", help="skip the keyframe-replay check (halves the time)")
    ap.add_argument("--json", type=Path, default=None, help="write the per-task rows and per-episode records here")
    args = ap.parse_args()
    world = LiberoWorld(args.suite)
    tasks = list(range(world.suite.num_tasks)) if args.tasks == ["all"] else [int(t) for t in args.tasks]
    seeds = range(args.first_seed, args.first_seed + args.placements)
    rows, episodes = [], []
    print("| task | expert success | steps median / max | keyframes median (min-max) | replay success | "
          "wall s |\n|---|---|---|---|---|---|", flush=True)
    for task in tasks:
        world.suite.check_task(task)
        name = world.suite.task_names[task]
        if name not in EXPERTS:
            raise SystemExit(f"no expert for task {task} ({name}); experts exist for {sorted(EXPERTS)}")
        t0 = time.perf_counter()
        results = []
        for seed in seeds:
            demo = record_demo(world, LiberoEpisode(task, seed=seed), EXPERTS[name])
            steps = world.control_steps
            replay_ok, replay_steps = (None, None) if args.no_replay else replay_keyframes(world, demo)
            results.append(dict(task=task, seed=seed, success=bool(demo.success), steps=steps,
                                keyframes=len(demo.keyframes), replay_success=replay_ok, replay_steps=replay_steps))
        wall = time.perf_counter() - t0
        ok = sum(r["success"] for r in results)
        steps = np.array([r["steps"] for r in results])
        kf = np.array([r["keyframes"] for r in results])
        replay = "-" if args.no_replay else f"{sum(bool(r['replay_success']) for r in results)}/{len(results)}"
        row = dict(task=task, name=name, successes=ok, placements=len(results), steps_median=float(np.median(steps)),
                   steps_max=int(steps.max()), keyframes_median=float(np.median(kf)), keyframes_min=int(kf.min()),
                   keyframes_max=int(kf.max()), replay=replay, wall_s=round(wall, 1),
                   failed_seeds=[r["seed"] for r in results if not r["success"]])
        rows.append(row)
        episodes += results
        print(f"| {task} {name} | {ok}/{len(results)} | {np.median(steps):.0f} / {steps.max()} | "
              f"{np.median(kf):.0f} ({kf.min()}-{kf.max()}) | {replay} | {wall:.0f} |", flush=True)
    world.close()
    if args.json:
        args.json.write_text(json.dumps({"suite": args.suite, "first_seed": args.first_seed,
                                         "placements": args.placements, "rows": rows, "episodes": episodes},
                                        indent=1))


if __name__ == "__main__":
    main()
