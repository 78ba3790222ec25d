"""How well does a checkpoint reconstruct the scene? The paper's Fig. 2 in numbers, on the validation demos.

    python -m benchmarks.reconstruction_quality CHECKPOINT [--demos 10] [--json out.json]

For every keyframe row of the first `--demos` validation demos (seeds from 1000: the observations evaluation
sees), hides a random `mask_ratio` of the patches from the encoder (seeded, the same patches for every
checkpoint) and decodes the whole grid with `PerAct3DPolicy.reconstruct`. Reports, on the hidden patches and on
the visible ones separately:
- occupancy IoU: voxels predicted occupied (p > 0.5) against the voxels that hold points, pooled over rows;
- RGB error: mean |predicted - observed| colour of the occupied voxels, in [0, 1] units (1/255 = one 8-bit level).
A checkpoint trained without reconstruction has untrained reconstruction heads: it is reported as such, not scored.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from benchmarks.common import VALIDATION_DATA, VALIDATION_DEMOS, VALIDATION_SEED, keyframe_rows, load_policy, record_demos

MASK_SEED = 0
BATCH = 4


def patch_sets_quality(rec, true_occupied: torch.Tensor, true_rgb: torch.Tensor) -> dict[str, torch.Tensor]:
    """Sums over one batch for the hidden and the visible patches: IoU's intersection and union, RGB error's
    total and count. true_occupied (B, P^3, p^3) bool, true_rgb (B, P^3, p^3, 3) in [-1, 1]."""
    b, n, p3 = true_occupied.shape
    pred_occupied = rec.occupancy.view(b, n, p3) > 0.5
    rgb_error = (rec.rgb.view(b, n, p3, 3) - true_rgb).abs().mean(-1) / 2  # (B, P^3, p^3), [0, 1] units
    sums = {}
    for name, patches in (("hidden", rec.hidden), ("visible", ~rec.hidden)):
        in_set = patches[..., None]  # (B, P^3, 1)
        t, p = true_occupied & in_set, pred_occupied & in_set
        sums[name] = torch.stack([(t & p).sum().double(), (t | p).sum().double(),
                                  rgb_error[t].sum().double(), t.sum().double()])
    return sums


def score(checkpoint: Path, demos: int, data: Path = VALIDATION_DATA) -> dict:
    from conversion.reader import open_dataset
    from lerobot_peract3d.masking import random_patch_mask

    policy = load_policy(checkpoint)
    cfg = policy.config
    if cfg.reconstruction == "none":
        return {"reconstruction": "none", "note": "trained without reconstruction: its heads are untrained"}
    ds = open_dataset("local/validation", data, episodes=list(range(demos)))
    rows = [i for i, _ in keyframe_rows(ds)]
    policy.eval()
    gen = torch.Generator().manual_seed(MASK_SEED)
    totals: dict[str, torch.Tensor] = {}
    with torch.inference_mode():
        for start in range(0, len(rows), BATCH):
            batch = torch.utils.data.default_collate([ds[i] for i in rows[start:start + BATCH]])
            b = len(rows[start:start + BATCH])
            n = (cfg.voxel_size // cfg.patch_size) ** 3
            hidden = random_patch_mask(b, n, cfg.mask_ratio, 1.0, generator=gen)  # (B, P^3) every row masked
            rec = policy.reconstruct(batch, hidden)
            vox = rec.voxels
            true_rgb = torch.zeros(b * n, cfg.patch_size**3, 3)
            true_rgb[vox.patch_sample * n + vox.patch_id] = vox.voxel_rgb
            for name, s in patch_sets_quality(rec, vox.occupancy, true_rgb.view(b, n, -1, 3)).items():
                totals[name] = totals.get(name, 0) + s
    out = {"reconstruction": cfg.reconstruction, "mask_scope": cfg.mask_scope, "mask_ratio": cfg.mask_ratio,
           "rows": len(rows), "demos": demos}
    for name, (inter, union, err, count) in totals.items():
        out[name] = {"occupancy_iou": float(inter / union.clamp(min=1)), "rgb_error": float(err / count.clamp(min=1)),
                     "occupied_voxels": int(count)}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.reconstruction_quality", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint", type=Path, help="a pretrained_model folder")
    ap.add_argument("--demos", type=int, default=10, help="the first N validation demos (seeds 1000 on)")
    ap.add_argument("--data", type=Path, default=VALIDATION_DATA)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    if args.data == VALIDATION_DATA:
        record_demos(VALIDATION_DATA, "local/validation", VALIDATION_SEED, VALIDATION_DEMOS)
    res = score(args.checkpoint, args.demos, args.data)
    print(json.dumps(res))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
