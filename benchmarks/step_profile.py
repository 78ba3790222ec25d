"""Where a training step and a select_action call spend their time, stage by stage, on the CPU:

    python -m benchmarks.step_profile [--threads 1 2] [--dataset data/open_drawer] [--repeats 8]

Each stage is a function of the policy's data path (observation.batch_to_points, the augmentations, the
voxelizer, the mask, the network's encode / query_latents / local / heads, the losses and the training log's
metrics, decode_actions), timed by wrapping it in this process only; backward and the optimizer step are timed
around their calls. A stage's figure is its wall time per call summed over a step, so nested stages are not
double counted (none of these calls another). With a recorded dataset the table also has LeRobot's data
loading of a batch (DataLoader + the preprocessor, lerobot-train's data_s). Inputs as benchmarks.policy_speed's:
the dataset's frames, else the tests' synthetic 4-camera scene. Each thread count runs in its own process.
"""

from __future__ import annotations

import argparse
import collections
import functools
import time
from pathlib import Path

from benchmarks.policy_speed import REPO, _batches, _run

STAGES = [  # (label, module, attribute path)
    ("observation (back-projection, checks)", "modeling_peract3d", "batch_to_points"),
    ("SE(3) augmentation", "modeling_peract3d", "se3_augment"),
    ("colour + finger augmentation", "modeling_peract3d", "color_augment"),
    ("colour + finger augmentation", "modeling_peract3d", "finger_augment"),
    ("voxelization", "voxelizer", "Voxelizer.__call__"),
    ("masking", "modeling_peract3d", "random_patch_mask"),
    ("encoder (patch embedding + Perceiver)", "network", "PerAct3DNetwork.encode"),
    ("decoder queries (query_latents)", "network", "PerAct3DNetwork.query_latents"),
    ("local U-Net", "network", "PerAct3DNetwork.local"),
    ("heads (offsets, reconstruction, action MLP)", "network", "PerAct3DNetwork.heads"),
    ("losses", "modeling_peract3d", "PerAct3DPolicy._loss_terms"),
    ("training-log metrics", "modeling_peract3d", "PerAct3DPolicy._training_metrics"),
    ("decoding", "modeling_peract3d", "decode_actions"),
]


def _instrument(totals: dict) -> None:
    """Wrap every stage so that its wall time adds to totals[label]."""
    import importlib

    for label, module, path in STAGES:
        owner = importlib.import_module(f"lerobot_peract3d.{module}")
        *parents, name = path.split(".")
        for p in parents:
            owner = getattr(owner, p)
        fn = getattr(owner, name)

        def timed(*a, _fn=fn, _label=label, **k):
            t = time.perf_counter()
            try:
                return _fn(*a, **k)
            finally:
                totals[_label] += time.perf_counter() - t

        setattr(owner, name, functools.wraps(fn)(timed))


def _profile(args, queue) -> None:
    import torch

    torch.set_num_threads(args.threads)
    totals: dict = collections.defaultdict(float)
    _instrument(totals)
    from lerobot_peract3d.configuration_peract3d import PerAct3DConfig
    from lerobot_peract3d.modeling_peract3d import PerAct3DPolicy

    batch, single, t_data, source = _batches(args, n_batches=10)
    torch.manual_seed(0)
    policy = PerAct3DPolicy(PerAct3DConfig(device="cpu"))
    opt = policy.config.get_optimizer_preset().build(policy.get_optim_params())

    def train_step():
        start = time.perf_counter()
        loss, _ = policy(batch)
        opt.zero_grad(set_to_none=True)
        t = time.perf_counter()
        loss.backward()
        totals["backward"] += time.perf_counter() - t
        t = time.perf_counter()
        opt.step()
        totals["optimizer (AdamW)"] += time.perf_counter() - t
        totals["total"] += time.perf_counter() - start

    @torch.no_grad()
    def act():
        start = time.perf_counter()
        policy.select_action(single)
        totals["total"] += time.perf_counter() - start

    tables = {}
    for name, fn, mode in (("training step", train_step, "train"), ("select_action", act, "eval")):
        getattr(policy, mode)()
        for _ in range(2):
            fn()
        totals.clear()
        for _ in range(args.repeats):
            fn()
        tables[name] = {k: v / args.repeats for k, v in totals.items()}
    queue.put(dict(tables=tables, data=t_data, source=source, threads=torch.get_num_threads()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=8)
    default_ds = REPO / "data" / "open_drawer"
    ap.add_argument("--dataset", type=Path, default=default_ds if (default_ds / "meta").is_dir() else None,
                    help="recorded LeRobotDataset root (default data/open_drawer when it exists)")
    ap.add_argument("--repo-id", default=None)
    args = ap.parse_args()

    results = {}
    for n in args.threads:
        args_n = argparse.Namespace(**{**vars(args), "threads": n})
        results[n] = _run(_profile, args_n)
    source = results[args.threads[0]]["source"]
    print(f"== stage times, ms per call (mean of {args.repeats}), batch {args.batch} for training, 1 for "
          f"select_action (the policy's defaults); inputs: {source}")
    for name in ("training step", "select_action"):
        labels = [s[0] for s in STAGES] + ["backward", "optimizer (AdamW)"]
        labels = list(dict.fromkeys(lab for lab in labels if any(lab in r["tables"][name] for r in results.values())))
        head = " | ".join(f"{n} thread{'s' if n > 1 else ''}" for n in args.threads)
        print(f"\n| {name} | {head} |\n|---|" + "---|" * len(args.threads))
        for lab in labels + ["total"]:
            cells = " | ".join(f"{1e3 * results[n]['tables'][name].get(lab, 0.0):.1f}" for n in args.threads)
            print(f"| {lab if lab != 'total' else '**total**'} | {cells} |")
        if name == "training step" and results[args.threads[0]]["data"] is not None:
            cells = " | ".join(f"{1e3 * results[n]['data']:.1f}" for n in args.threads)
            print(f"| LeRobot data loading (DataLoader + preprocessor, not in the total) | {cells} |")


if __name__ == "__main__":
    main()
