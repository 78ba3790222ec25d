"""Speed of peract3d against a dense PerAct-style baseline of the same sizes, on the CPU, in one run:

    python -m benchmarks.policy_speed [--threads 2] [--dataset data/open_drawer]

Prints side by side: training step (forward + backward + AdamW) at batch 8, select_action latency at batch 1
(back-projection and voxelization included), voxelizer throughput, and each model's peak resident memory (each
model runs in its own spawned process, so the peaks are separate). With a recorded dataset it also times
LeRobot's data loading of a batch of 8 (DataLoader + the policy's preprocessor, what lerobot-train logs as
data_s) and runs our model on those real frames; without one, on the synthetic 4-camera scene of the tests.

The dense baseline (benchmarks/dense_peract.py) costs ~1.5 TFLOP per sample forward: it is timed at batch 1
with a single repeat and no warm-up, and its batch-8 training step is that figure x 8 (extrapolated: the
convolutions that dominate it scale linearly with batch). `--dense-grid` shrinks its grid for a quick check.
On a 2-core machine where another job holds a core, use --threads 1: two OpenMP threads competing with it
for one core run ~10-40x slower, which measures the contention, not the policy.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import resource
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _timeit(fn, repeats: int, warmup: bool = True) -> float:
    """Mean seconds per call, by torch.utils.benchmark's Timer at the process's thread count."""
    import torch
    from torch.utils.benchmark import Timer

    if warmup:
        fn()
    timer = Timer(stmt="fn()", globals={"fn": fn}, num_threads=torch.get_num_threads())
    return timer.timeit(repeats).mean


def _batches(args, n_batches: int):
    """(batch of args.batch, single frame batch, data loading s/batch or None, source description)."""
    import torch

    from lerobot_peract3d.configuration_peract3d import PerAct3DConfig

    if args.dataset is None:
        sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the tests' synthetic scene
        from synthetic_scene import frame, to_policy_batch

        frames = [frame(box_centre=(0.05 + 0.03 * i, 0.02 * i, 0.9), seed=i) for i in range(args.batch)]
        return to_policy_batch(frames), to_policy_batch(frames[:1]), None, "synthetic box scene (tests/synthetic_scene.py)"

    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.utils.feature_utils import dataset_to_policy_features

    ds = LeRobotDataset(args.repo_id or f"local/{args.dataset.name}", root=args.dataset, depth_output_unit="m")
    cfg = PerAct3DConfig(device="cpu")
    feats = dataset_to_policy_features(ds.meta.features)
    cfg.output_features = {k: f for k, f in feats.items() if k == "action"}
    cfg.input_features = {k: f for k, f in feats.items() if k != "action"}
    pre, _ = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    gen = torch.Generator().manual_seed(0)
    loader = torch.utils.data.DataLoader(ds, batch_size=args.batch, shuffle=True, num_workers=0, generator=gen,
                                         drop_last=True)
    it = iter(loader)

    def load():  # the lerobot-train loop's data_s: next batch, uint8 cameras to float, preprocessor
        nonlocal it
        try:
            batch = next(it)
        except StopIteration:
            it = iter(loader)
            batch = next(it)
        for key in ds.meta.camera_keys:
            if key in batch and batch[key].dtype == torch.uint8:
                batch[key] = batch[key].float() / 255.0
        return pre(batch)

    batch = load()
    t_data = _timeit(load, n_batches, warmup=False)
    single = {k: (v[:1] if isinstance(v, (torch.Tensor, list)) else v) for k, v in batch.items()}
    return batch, single, t_data, f"{ds.num_frames} recorded frames of {args.dataset}"


def _ours(args, queue) -> None:
    import torch

    torch.set_num_threads(args.threads)
    from lerobot_peract3d.configuration_peract3d import PerAct3DConfig
    from lerobot_peract3d.modeling_peract3d import PerAct3DPolicy
    from lerobot_peract3d.observation import batch_to_points

    batch, single, t_data, source = _batches(args, n_batches=10)
    rss_imports = _rss_mb()
    torch.manual_seed(0)
    policy = PerAct3DPolicy(PerAct3DConfig(device="cpu", reconstruction=args.reconstruction,
                                           inference_shifts=args.inference_shifts,
                                           translation_window_cm=args.translation_window_cm))
    opt = policy.config.get_optimizer_preset().build(policy.get_optim_params())  # what lerobot-train builds

    def train_step():
        policy.train()
        loss, _ = policy(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    def act():
        policy.eval()
        policy.select_action(single)

    obs = batch_to_points(batch, policy.config)
    points, colors, valid = obs.points, obs.colors, obs.valid
    t_vox = _timeit(lambda: policy.voxelizer(points, colors, valid), args.repeats)
    t_train = _timeit(train_step, args.repeats)
    t_act = _timeit(act, args.repeats * 4)
    queue.put(dict(params=sum(p.numel() for p in policy.parameters()), train=t_train, act=t_act,
                   vox_pts=points.shape[0] * points.shape[1] / t_vox, vox_s=t_vox, data=t_data, source=source,
                   rss=_rss_mb(), rss_imports=rss_imports, threads=torch.get_num_threads()))


def _dense(args, queue) -> None:
    import torch

    torch.set_num_threads(args.threads)
    sys.path.insert(0, str(REPO))
    from benchmarks.dense_peract import DensePerAct
    from lerobot_peract3d.action_codec import ActionCodec
    from lerobot_peract3d.configuration_peract3d import PerAct3DConfig
    from lerobot_peract3d.dataset_contract import resolve_config
    from lerobot_peract3d.observation import batch_to_points
    from lerobot_peract3d.voxelizer import Voxelizer

    batch, single, _, source = _batches(args, n_batches=0 if args.dataset is None else 1)
    rss_imports = _rss_mb()
    g = args.dense_grid
    cfg = PerAct3DConfig(device="cpu", voxel_size=g)
    resolve_config(cfg)
    vox = Voxelizer(cfg.scene_bounds, g, cfg.patch_size)
    codec = ActionCodec(cfg.scene_bounds, g, cfg.rotation_resolution_deg)
    torch.manual_seed(0)
    net = DensePerAct(grid=g)
    opt = torch.optim.AdamW(net.parameters(), lr=5e-4, weight_decay=1e-6)
    obs = batch_to_points(single, cfg)
    points, colors, valid, proprio, tasks = obs.points, obs.colors, obs.valid, obs.proprio, obs.tasks
    t_dense = _timeit(lambda: vox(points, colors, valid).dense(), 1)
    tg = codec.encode(single["action"].float().reshape(-1, 9))

    def train_step():
        net.train()
        grid = vox(points, colors, valid).dense()
        loss = net.loss(grid, proprio, tasks, tg.flat_index, tg.rotation, tg.gripper, tg.collision)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    @torch.no_grad()
    def act():
        net.eval()
        o = batch_to_points(single, cfg)
        trans, other = net(vox(o.points, o.colors, o.valid).dense(), o.proprio, o.tasks)
        flat = trans.argmax(-1)
        ijk = torch.stack([flat // (g * g), (flat // g) % g, flat % g], -1)
        nb = codec.num_rotation_bins
        return codec.action_from_classes(ijk, other[:, :3 * nb].reshape(-1, 3, nb).argmax(-1), other[:, 3 * nb:3 * nb + 2].argmax(-1),
                            other[:, 3 * nb + 2:].argmax(-1))

    t_train = _timeit(train_step, args.dense_repeats, warmup=False)
    t_act = _timeit(act, args.dense_repeats, warmup=False)
    queue.put(dict(params=sum(p.numel() for p in net.parameters()), train1=t_train, act=t_act,
                   dense_pts=points.shape[1] / t_dense, source=source, rss=_rss_mb(), rss_imports=rss_imports,
                   threads=torch.get_num_threads()))


def _child(target, args, queue) -> None:
    try:
        target(args, queue)
    except BaseException:
        import traceback

        queue.put({"error": traceback.format_exc()})


def _run(target, args) -> dict:
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_child, args=(target, args, queue))
    proc.start()
    out = queue.get()
    proc.join()
    if "error" in out:
        raise RuntimeError(f"{target.__name__} failed:\n{out['error']}")
    return out


def main() -> None:
    from lerobot_peract3d.configuration_peract3d import RECONSTRUCTION_MODES, PerAct3DConfig

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=5)
    # the policy's own defaults (the recipe), so a bare run times what users run
    ap.add_argument("--reconstruction", default=PerAct3DConfig.reconstruction, choices=RECONSTRUCTION_MODES)
    ap.add_argument("--inference-shifts", type=int, default=PerAct3DConfig.inference_shifts,
                    help="select_action's shifted copies (1, 3 or 5; default the policy's)")
    ap.add_argument("--translation-window-cm", type=float, default=PerAct3DConfig.translation_window_cm,
                    help="select_action's translation window (0: the argmax voxel; default the policy's)")
    default_ds = REPO / "data" / "open_drawer"
    ap.add_argument("--dataset", type=Path, default=default_ds if (default_ds / "meta").is_dir() else None,
                    help="recorded LeRobotDataset root (default data/open_drawer when it exists)")
    ap.add_argument("--repo-id", default=None)
    ap.add_argument("--dense-grid", type=int, default=100, help="grid of the dense baseline (100 = PerAct's)")
    ap.add_argument("--dense-repeats", type=int, default=1)
    ap.add_argument("--skip-dense", action="store_true")
    args = ap.parse_args()

    t0 = time.perf_counter()
    ours = _run(_ours, args)
    dense = None if args.skip_dense else _run(_dense, args)
    b = args.batch
    print(f"== peract3d vs dense PerAct-style baseline: {ours['threads']} torch thread(s), inputs: {ours['source']}")
    print(f"   peract3d: {ours['params'] / 1e6:.2f} M params, 100^3 grid, reconstruction {args.reconstruction}, "
          f"inference_shifts {args.inference_shifts}, translation_window_cm "
          f"{args.translation_window_cm:g}; "
          + ("dense baseline skipped" if dense is None else
             f"dense: {dense['params'] / 1e6:.2f} M params, {args.dense_grid}^3 grid, action losses only"))
    rows = [("training step, batch %d" % b, f"{ours['train'] * 1e3:.0f} ms ({args.repeats} repeats)",
             None if dense is None else f"{dense['train1'] * b:.1f} s  EXTRAPOLATED = {b} x {dense['train1']:.1f} s "
             f"measured at batch 1 ({args.dense_repeats} repeat, cold)"),
            ("select_action, batch 1", f"{ours['act'] * 1e3:.1f} ms ({args.repeats * 4} repeats)",
             None if dense is None else f"{dense['act']:.1f} s (forward only, {args.dense_repeats} repeat, cold)"),
            ("voxelizer", f"{ours['vox_pts'] / 1e6:.1f} M points/s (sparse patches)",
             None if dense is None else f"{dense['dense_pts'] / 1e6:.1f} M points/s (same voxelizer + dense 10-ch grid)"),
            ("peak RSS (own process)", f"{ours['rss']:.0f} MB ({ours['rss_imports']:.0f} MB before the model)",
             None if dense is None else f"{dense['rss']:.0f} MB ({dense['rss_imports']:.0f} MB before the model)")]
    w = max(len(r[1]) for r in rows) + 2
    print(f"   {'':24s} {'peract3d':{w}s} dense PerAct-style")
    for name, a, d in rows:
        print(f"   {name:24s} {a:{w}s} {d or '-'}")
    if ours["data"] is not None:
        verdict = "below" if ours["data"] < ours["train"] else "ABOVE"
        print(f"   LeRobot data loading, batch {b} (DataLoader num_workers=0 + preprocessor, lerobot-train's data_s): "
              f"{ours['data'] * 1e3:.0f} ms/batch, {verdict} our update time {ours['train'] * 1e3:.0f} ms")
    else:
        print("   LeRobot data loading: no recorded dataset given (--dataset), not measured")
    ok = [ours["train"] <= 0.5, ours["act"] <= 0.1] + ([ours["data"] < ours["train"]] if ours["data"] else [])
    print(f"   targets (train <= 0.5 s, select_action <= 100 ms, data < update): {'met' if all(ok) else 'NOT met'}; "
          f"wall {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
