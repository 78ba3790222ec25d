"""Speed of the peract3d policy on the CPU at the default (paper) size: python -m benchmarks.policy_speed

Prints: training step (forward + backward + AdamW) at batch 8, select_action at batch 1, voxelizer points/s,
and the process's peak resident memory. Uses the synthetic 4-camera scene of the tests (65,536 points/frame).
On a 2-core machine where another job holds a core, use --threads 1: two OpenMP threads competing with it
for one core run ~10-40x slower, which measures the contention, not the policy.
"""

from __future__ import annotations

import argparse
import resource
import sys
import time
from pathlib import Path

import torch


def _timeit(fn, repeats: int) -> float:
    fn()  # warm-up
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - t0) / repeats


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--reconstruction", default="masked", choices=["none", "full", "masked"])
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from peract3d_scene import frame, to_policy_batch

    from lerobot_peract3d.configuration_peract3d import PerAct3DConfig
    from lerobot_peract3d.modeling_peract3d import PerAct3DPolicy

    torch.manual_seed(0)
    policy = PerAct3DPolicy(PerAct3DConfig(device="cpu", reconstruction=args.reconstruction))
    opt = torch.optim.AdamW(policy.get_optim_params(), lr=5e-4, weight_decay=1e-6)
    frames = [frame(box_centre=(0.05 + 0.03 * i, 0.02 * i, 0.9), seed=i) for i in range(args.batch)]
    batch, single = to_policy_batch(frames), to_policy_batch(frames[:1])

    def train_step():
        policy.train()
        loss, _ = policy(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    def act():
        policy.eval()
        policy.select_action(single)

    points, colors, valid, _, _ = policy._observation(batch)
    t_vox = _timeit(lambda: policy.voxelizer(points, colors, valid), args.repeats)
    t_train = _timeit(train_step, args.repeats)
    t_act = _timeit(act, args.repeats * 4)
    n = sum(p.numel() for p in policy.parameters())
    print(f"params {n / 1e6:.2f} M, threads {torch.get_num_threads()}, reconstruction {args.reconstruction}")
    print(f"train step batch {args.batch}: {t_train * 1e3:.0f} ms")
    print(f"select_action batch 1: {t_act * 1e3:.1f} ms")
    print(f"voxelizer: {points.shape[0] * points.shape[1] / t_vox / 1e6:.1f} M points/s "
          f"({points.shape[0]} x {points.shape[1]} points in {t_vox * 1e3:.1f} ms)")
    print(f"peak RSS: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")


if __name__ == "__main__":
    main()
