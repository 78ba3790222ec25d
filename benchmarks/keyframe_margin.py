"""Which of a policy's keyframe errors fail a task: the expert's keyframes replayed with one of them changed.

    python -m benchmarks.keyframe_margin --tasks open_the_middle_drawer_of_the_cabinet --keyframe pull \\
        --move-cm 0 1 2 3 4 --placements 20 --first-seed 1000
    python -m benchmarks.keyframe_margin --substitute errors.json --tasks open_the_middle_drawer_of_the_cabinet

A policy's keyframe that lands a few centimetres off the expert's (`benchmarks.keyframe_errors`) fails or not by
the task's margin. For each fresh LIBERO placement (seeds from `--first-seed`, never the benchmark's fixed initial
states) the expert records its demo; then its keyframe actions are replayed (`benchmarks.libero_experts`) with one
keyframe changed:
- `--move-cm`: the keyframe named `--keyframe` (`Demo.keyframe_names`; the first of that name) moved `d` cm
  toward the keyframe before it (`--toward previous`: short of it), after it (`--toward next`), or sideways to
  the way in (`--toward sideways`, level, to its left seen from above; negative `d` to its right), for each `d`;
- `--substitute`: each keyframe in turn replaced by the policy's action at that step in a `keyframe_errors` report
  of LIBERO episodes (their placements, not `--placements`). The policy chose a step's action from where its own
  earlier keyframes left the arm and the scene: past a step that moved the scene otherwise, read it with care.
A success is LIBERO's, within the suite's control-step limit; each replay also records where it left the scene's
fixture joints (`World.fixture_joints`: how far a drawer opened).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from benchmarks.libero_experts import replay_keyframes
from lerobot_peract3d.sim.demo import record_demo

TOWARD = ("previous", "next", "sideways")
UP = np.array([0.0, 0.0, 1.0])


def moved(actions: np.ndarray, k: int, distance_m: float, toward: str = "previous") -> np.ndarray:
    """(K, 9) keyframe actions with keyframe k's position moved `distance_m` toward the keyframe before it
    (`previous`: short of it along the arm's way in), toward the keyframe after it (`next`: e.g. a grasp moved out
    along the pull that follows), or `sideways`: level and square to the way in from the keyframe before, to its
    left seen from above (negative: to its right; e.g. a pull dragged along the handle's bar). The arm's start is
    not a keyframe, so keyframe 0 has no previous one."""
    if toward not in TOWARD:
        raise ValueError(f"toward must be one of {TOWARD}, not {toward!r}")
    j = k + 1 if toward == "next" else k - 1
    if not (0 <= k < len(actions) and 0 <= j < len(actions)):
        raise ValueError(f"keyframe {k} has no {'next' if toward == 'next' else 'previous'} keyframe among "
                         f"{len(actions)}")
    way = actions[j, :3] - actions[k, :3]
    if toward == "sideways":
        way = np.cross(UP, actions[k, :3] - actions[j, :3])  # level, square to the way in, to its left
    length = float(np.linalg.norm(way))
    if length < 1e-6:
        raise ValueError(f"keyframe {k} is where keyframe {j} is, or straight above or below it: no way between "
                         f"them to move {toward}")
    out = actions.copy()
    out[k, :3] += distance_m * way / length
    return out


def substituted(actions: np.ndarray, k: int, action) -> np.ndarray:
    """(K, 9) keyframe actions with keyframe k replaced by `action` (9-D)."""
    out = actions.copy()
    out[k] = np.asarray(action, dtype=out.dtype)
    return out


def expert_of(world, name: str):
    """(task index, scripted expert) of a task of the world's suite, refusing a task without one."""
    from lerobot_peract3d.sim.libero.experts import EXPERTS

    task = world.suite.task_index(name)
    if name not in EXPERTS:
        raise SystemExit(f"no expert for task {name!r}; experts exist for {sorted(EXPERTS)}")
    return task, EXPERTS[name]


def replay_within_limit(world, demo, actions: np.ndarray) -> tuple[bool, int]:
    """Replay `actions` from the demo's start; (LIBERO's success within the suite's control-step limit, steps)."""
    success, steps = replay_keyframes(world, demo, actions)
    return bool(success and steps <= world.max_control_steps), steps


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.keyframe_margin", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", default="libero_goal")
    ap.add_argument("--tasks", nargs="+", required=True, help="task names of the suite")
    ap.add_argument("--keyframe", default=None, help="with --move-cm: the keyframe to move, by its name (e.g. pull)")
    ap.add_argument("--substitute", type=Path, default=None, help="a keyframe_errors --world libero report")
    ap.add_argument("--move-cm", nargs="+", type=float, default=[0, 1, 2, 3, 4])
    ap.add_argument("--toward", choices=TOWARD, default="previous")
    ap.add_argument("--placements", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=1000)
    ap.add_argument("--json", type=Path, default=None, help="write every replay here")
    args = ap.parse_args(argv)
    if (args.keyframe is None) == (args.substitute is None):
        ap.error("give --keyframe (with --move-cm) or --substitute, one of them")
    if args.substitute is not None:
        return substitute(args)

    from lerobot_peract3d.sim.libero.world import LiberoEpisode, LiberoWorld

    world = LiberoWorld(args.suite)
    rows, replays = [], []
    way = "sideways" if args.toward == "sideways" else f"toward {args.toward}"
    print("| task | keyframe | " + " | ".join(f"{d:g} cm {way}" for d in args.move_cm) + " |")
    print("|---|---|" + "---|" * len(args.move_cm), flush=True)
    try:
        for name in args.tasks:
            task, expert = expert_of(world, name)
            ok = {d: 0 for d in args.move_cm}
            for seed in range(args.first_seed, args.first_seed + args.placements):
                demo = record_demo(world, LiberoEpisode(task, seed=seed), expert)
                names = demo.keyframe_names()
                if args.keyframe not in names:
                    raise SystemExit(f"{name}, seed {seed}: no keyframe {args.keyframe!r}; its keyframes: {names}")
                k = names.index(args.keyframe)
                for d in args.move_cm:
                    success, steps = replay_within_limit(world, demo,
                                                         moved(demo.keyframe_actions(), k, d / 100, args.toward))
                    ok[d] += success
                    replays.append(dict(task=name, seed=seed, expert_success=bool(demo.success), keyframe=k,
                                        move_cm=d, toward=args.toward, success=success, control_steps=steps,
                                        fixture_joints=world.fixture_joints()))
            rows.append(dict(task=name, keyframe=args.keyframe, placements=args.placements,
                             successes={str(d): n for d, n in ok.items()}))
            print(f"| {name} | {args.keyframe} | " + " | ".join(f"{ok[d]}/{args.placements}" for d in args.move_cm)
                  + " |", flush=True)
    finally:
        world.close()
    if args.json:
        args.json.write_text(json.dumps({"suite": args.suite, "first_seed": args.first_seed, "rows": rows,
                                         "replays": replays}, indent=1))
    return 0


def substitute(args) -> int:
    from lerobot_peract3d.sim.libero.world import LiberoEpisode, LiberoWorld

    report = json.loads(args.substitute.read_text())
    world = LiberoWorld(args.suite)
    replays = []
    print("| task | step (expert's keyframe) | replays that succeed with the policy's action there |")
    print("|---|---|---|", flush=True)
    try:
        for name in args.tasks:
            if name not in report:
                raise SystemExit(f"{args.substitute} has no episodes of {name!r}; it has {sorted(report)}")
            task, expert = expert_of(world, name)
            tally: dict[tuple[int, str], list[bool]] = {}
            for episode in report[name]:
                seed = episode["episode_seed"]
                demo = record_demo(world, LiberoEpisode(task, seed=seed), expert)
                if demo.keyframe_names() != episode["expert_keyframes"]:
                    raise SystemExit(f"{name}, seed {seed}: the expert's keyframes {demo.keyframe_names()} are not "
                                     f"the report's {episode['expert_keyframes']} (another expert recorded it)")
                for k in range(len(episode["steps"])):
                    success, steps = replay_within_limit(
                        world, demo, substituted(demo.keyframe_actions(), k, episode["steps"][k]["action"]))
                    tally.setdefault((k, episode["expert_keyframes"][k]), []).append(success)
                    replays.append(dict(task=name, seed=seed, step=k, success=success, control_steps=steps,
                                        policy_success=episode["success"], fixture_joints=world.fixture_joints()))
            for (k, keyframe), ok in sorted(tally.items()):
                print(f"| {name} | {k} ({keyframe}) | {sum(ok)}/{len(ok)} |", flush=True)
    finally:
        world.close()
    if args.json:
        args.json.write_text(json.dumps({"suite": args.suite, "substitute": str(args.substitute),
                                         "replays": replays}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
