"""Expert success and keyframe-replay success per condition and drawer, and the world's speed.

    python -m benchmarks.expert --seeds 20            # the full table (6 conditions x 3 drawers x 20 seeds)
    python -m benchmarks.expert --seeds 2 --conditions open_drawer small_body

Replay resets the same episode and sends only the demo's keyframe actions through the keyframe env's
`execute_keyframe`: it shows that the policy's action space can solve the task.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from tqdm import tqdm

from lerobot_peract3d.schema import CONDITIONS, DRAWERS
from lerobot_peract3d.sim.demo import record_demo
from lerobot_peract3d.sim.drawer.expert import plan
from lerobot_peract3d.sim.keyframe_env import execute_keyframe
from lerobot_peract3d.sim.drawer.world import CabinetWorld, draw_episode


def replay(world: CabinetWorld, demo) -> bool:
    world.reset_episode(demo.episode)
    gripper_open = True
    for action in demo.keyframe_actions():
        gripper_open = execute_keyframe(world, action, gripper_open)
    return world.success()


def step_times(world: CabinetWorld, n: int = 40) -> tuple[float, float]:
    world.reset_episode(draw_episode(0))
    zero = np.zeros(7)
    t = time.perf_counter()
    for _ in range(n):
        world.step(zero)
    bare = (time.perf_counter() - t) / n
    t = time.perf_counter()
    for _ in range(n):
        world.step(zero)
        world.render_frames()
    return bare, (time.perf_counter() - t) / n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--conditions", nargs="+", default=list(CONDITIONS))
    ap.add_argument("--log", default=None, help="append one JSON line per episode here as results come in")
    args = ap.parse_args()
    world = CabinetWorld(draw_episode(0))
    bare, with_cams = step_times(world)
    episode_s, keyframe_counts = [], []
    jobs = [(c, d, s) for c in args.conditions for d in DRAWERS for s in range(args.seeds)]
    results: dict[tuple[str, str], list[tuple[bool, bool]]] = {}
    for cond, drawer, seed in tqdm(jobs, desc="expert episodes"):
        t = time.perf_counter()
        demo = record_demo(world, draw_episode(seed, cond, drawer), plan)
        episode_s.append(time.perf_counter() - t)
        keyframe_counts.append(len(demo.keyframes))
        ok_replay = replay(world, demo) if demo.success else False
        results.setdefault((cond, drawer), []).append((demo.success, ok_replay))
        if args.log:
            with open(args.log, "a") as f:
                f.write(json.dumps({"condition": cond, "drawer": drawer, "seed": seed, "expert": demo.success,
                                    "replay": ok_replay, "keyframes": len(demo.keyframes),
                                    "seconds": round(episode_s[-1], 2)}) + "\n")
    world.close()
    print("\n| condition | drawer | expert success | keyframe replay success |\n|---|---|---|---|")
    for (cond, drawer), r in results.items():
        e = sum(a for a, _ in r)
        k = sum(b for _, b in r)
        print(f"| {cond} | {drawer} | {e}/{len(r)} ({100 * e / len(r):.0f}%) | {k}/{len(r)} ({100 * k / len(r):.0f}%) |")
    print(f"\ncontrol step: {bare * 1e3:.1f} ms without cameras, {with_cams * 1e3:.1f} ms with 4 RGB-D cameras 128x128")
    print(f"expert episode without rendering: {np.mean(episode_s):.2f} s mean; keyframes per demo: "
          f"{np.mean(keyframe_counts):.1f} (min {min(keyframe_counts)}, max {max(keyframe_counts)})")


if __name__ == "__main__":
    main()
