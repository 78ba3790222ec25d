"""Draw what a trained peract3d checkpoint sees and predicts on one recorded frame (the paper's Fig. 2, plus the
action):

    python -m lerobot_peract3d.visualize --checkpoint outputs/train/x/checkpoints/last/pretrained_model \
        --dataset data/open_drawer --frame 40 --out fig.png

Four 3D panels over the workspace grid: (a) the input voxels, coloured by their mean RGB; (b) the reconstruction
without masking and (c) with the paper's masking (a random `mask_ratio` of the patches hidden from the encoder):
the voxels with p(occupied) > 0.5, in predicted RGB; (d) the translation heatmap (the most likely voxels,
coloured by probability) with the chosen voxel (star) and the dataset's next keyframe (cross).
`--frame` is a dataset index, or a frame within `--episode` when that is given. A checkpoint trained with
reconstruction "none" has untrained reconstruction heads: (b) and (c) then show noise, and the title says so.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

MAX_POINTS = 40_000  # scatter points per panel (more make the PNG slow to draw and no clearer)
HEATMAP_VOXELS = 3000  # most likely voxels drawn in the translation panel


def _subsample(n: int, k: int, rng: np.random.Generator) -> np.ndarray:
    return np.arange(n) if n <= k else np.sort(rng.choice(n, k, replace=False))


def load_frame(root: Path, frame: int, episode: int | None, repo_id: str | None):
    """One frame of a recorded dataset as a batch of 1 (metres), and its dataset index."""
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(repo_id or f"local/{root.name}", root=root, depth_output_unit="m")
    index = frame
    if episode is not None:
        start = int(ds.meta.episodes["dataset_from_index"][episode])
        stop = int(ds.meta.episodes["dataset_to_index"][episode])
        if not 0 <= frame < stop - start:
            raise ValueError(f"episode {episode} has {stop - start} frames; --frame {frame} is outside")
        index = start + frame
    if not 0 <= index < len(ds):
        raise ValueError(f"the dataset has {len(ds)} frames; frame {index} is outside")
    return torch.utils.data.default_collate([ds[index]]), index


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m lerobot_peract3d.visualize", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", type=Path, required=True, help="a pretrained_model folder (config.json, "
                    "model.safetensors; policy_preprocessor.json is used when present)")
    ap.add_argument("--dataset", type=Path, required=True, help="LeRobotDataset root written by conversion.record")
    ap.add_argument("--repo-id", default=None, help="dataset repo id (default local/<root folder name>)")
    ap.add_argument("--frame", type=int, default=0)
    ap.add_argument("--episode", type=int, default=None)
    ap.add_argument("--mask-seed", type=int, default=0, help="seed of the random patch mask of panel (c)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=Path("fig.png"))
    return ap.parse_args(argv)


def reconstruct_frame(args: argparse.Namespace):
    """The policy, the frame's batch (through the checkpoint's preprocessor when it has one), its reconstruction
    without and with a random patch mask, and the frame's index."""
    import torch

    from lerobot_peract3d.masking import random_patch_mask
    from lerobot_peract3d.modeling_peract3d import PerAct3DPolicy

    torch.set_num_threads(args.threads)
    policy = PerAct3DPolicy.from_pretrained(args.checkpoint)
    policy.eval()
    cfg = policy.config
    batch, index = load_frame(args.dataset, args.frame, args.episode, args.repo_id)
    if (args.checkpoint / "policy_preprocessor.json").is_file():
        from lerobot.policies.factory import make_pre_post_processors

        pre, _ = make_pre_post_processors(cfg, pretrained_path=str(args.checkpoint))
        batch = pre(batch)
    gen = torch.Generator().manual_seed(args.mask_seed)
    n_patches = (cfg.voxel_size // cfg.patch_size) ** 3
    hidden = random_patch_mask(1, n_patches, cfg.mask_ratio, 1.0, generator=gen)
    return policy, batch, policy.reconstruct(batch), policy.reconstruct(batch, hidden), index


class Figure:
    """The four 3D panels over the policy's grid: voxel centres in world metres, the input's occupancy."""

    def __init__(self, cfg, full):
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        import torch

        from lerobot_peract3d.voxelizer import patch_major_to_ijk

        g, p = cfg.voxel_size, cfg.patch_size
        self.lo, self.hi = np.array(cfg.scene_bounds[:3]), np.array(cfg.scene_bounds[3:])
        self.centres = self.lo + (patch_major_to_ijk(torch.arange(g**3), g, p).numpy() + 0.5) * (self.hi - self.lo) / g
        vox = full.voxels
        self.true = vox.occupancy.reshape(-1).numpy()  # (G^3,) patch-major
        self.input_rgb = np.zeros((g**3, 3), np.float32)
        rows = (vox.patch_id[:, None] * p**3 + torch.arange(p**3)[None]).reshape(-1).numpy()
        self.input_rgb[rows] = vox.voxel_rgb.reshape(-1, 3).numpy()
        self.plt, self.fig = plt, plt.figure(figsize=(16, 4.6))
        self.rng = np.random.default_rng(0)

    def f1(self, pred: np.ndarray) -> float:
        return 2 * float((pred & self.true).sum()) / max(int(pred.sum() + self.true.sum()), 1)

    def panel(self, k: int, title: str):
        ax = self.fig.add_subplot(1, 4, k, projection="3d")
        ax.set_xlim(self.lo[0], self.hi[0])
        ax.set_ylim(self.lo[1], self.hi[1])
        ax.set_zlim(self.lo[2], self.hi[2])
        ax.set_box_aspect((1, 1, 1))
        ax.view_init(elev=25, azim=200)
        for set_label, name in ((ax.set_xlabel, "x"), (ax.set_ylabel, "y"), (ax.set_zlabel, "z")):
            set_label(f"{name} (m)", fontsize=7)
        ax.tick_params(labelsize=6)
        ax.set_title(title, fontsize=9)
        return ax

    def voxels(self, ax, ids: np.ndarray, colours: np.ndarray, size: float = 2.0, alpha: float = 1.0) -> None:
        keep = _subsample(len(ids), MAX_POINTS, self.rng)
        c = self.centres[ids[keep]]
        ax.scatter(c[:, 0], c[:, 1], c[:, 2], c=colours[keep], s=size, marker="s", linewidths=0, alpha=alpha,
                   depthshade=False)

    def occupied(self) -> np.ndarray:
        return np.nonzero(self.true)[0]

    def reconstruction_panels(self, cfg, full, masked) -> None:
        """(a) the input grid, (b) and (c) its reconstruction without and with masking."""
        occ_ids = self.occupied()
        self.voxels(self.panel(1, f"(a) input: {len(occ_ids)} occupied voxels of {cfg.voxel_size}^3"), occ_ids,
                    np.clip((self.input_rgb[occ_ids] + 1) / 2, 0, 1))
        untrained = " (reconstruction untrained: 'none')" if cfg.reconstruction == "none" else ""
        for k, (rec, name) in enumerate(((full, "(b) reconstruction, no masking"),
                                         (masked, f"(c) reconstruction, {cfg.mask_ratio:.0%} of patches masked")), 2):
            pred = (rec.occupancy[0] > 0.5).numpy()
            ids = np.nonzero(pred)[0]
            rgb = np.clip((rec.rgb[0].numpy()[ids] + 1) / 2, 0, 1)
            self.voxels(self.panel(k, f"{name}{untrained}\n{len(ids)} voxels p>0.5, F1 vs input {self.f1(pred):.2f}"),
                        ids, rgb)

    def translation_panel(self, full, target: np.ndarray) -> float:
        """(d) the translation distribution's most likely voxels, the chosen position and the next keyframe's;
        returns the chosen position's error, cm."""
        ax = self.panel(4, "")
        ax.computed_zorder = False  # draw the markers on top of the voxels
        lp = full.translation_log_probs[0]
        top = lp.topk(min(HEATMAP_VOXELS, lp.numel())).indices.numpy()
        prob = lp.exp().numpy()
        top = top[prob[top] >= prob[top[0]] * 1e-3]  # the voxels within 3 decades of the best
        occ_ids = self.occupied()
        self.voxels(ax, occ_ids, np.full((len(occ_ids), 3), 0.6), size=1.0, alpha=0.12)
        c = self.centres[top]
        sc = ax.scatter(c[:, 0], c[:, 1], c[:, 2], c=np.log10(prob[top]), cmap="plasma", s=10, marker="s",
                        linewidths=0, depthshade=False, zorder=2)
        chosen = full.action[0, :3].numpy()
        ax.scatter(*chosen, marker="*", s=260, c="cyan", edgecolors="k", depthshade=False, zorder=4,
                   label="chosen voxel")
        ax.scatter(*target, marker="X", s=140, c="lime", edgecolors="k", depthshade=False, zorder=3,
                   label="next keyframe")
        err_cm = float(np.linalg.norm(chosen - target) * 100)
        ax.set_title(f"(d) translation: {len(top)} voxels with p > 1e-3 max\nchosen vs next keyframe: {err_cm:.1f} cm",
                     fontsize=9)
        ax.legend(fontsize=7, loc="upper left")
        self.fig.colorbar(sc, ax=ax, shrink=0.6, pad=0.12, label="log10 p(voxel)")
        return err_cm

    def save(self, title: str, out: Path) -> None:
        self.fig.suptitle(title, fontsize=9)
        self.fig.tight_layout()
        out.parent.mkdir(parents=True, exist_ok=True)
        self.fig.savefig(out, dpi=110)
        self.plt.close(self.fig)


def main(argv=None) -> int:
    args = parse_args(argv)
    if not (args.checkpoint / "config.json").is_file():
        print(f"error: {args.checkpoint} holds no config.json (pass a pretrained_model folder)", file=sys.stderr)
        return 2
    if not (args.dataset / "meta" / "info.json").is_file():
        print(f"error: no LeRobot dataset at {args.dataset}", file=sys.stderr)
        return 2
    from lerobot_peract3d import schema

    policy, batch, full, masked, index = reconstruct_frame(args)
    cfg = policy.config
    fig = Figure(cfg, full)
    fig.reconstruction_panels(cfg, full, masked)
    err_cm = fig.translation_panel(full, batch[schema.ACTION_KEY][0, :3].float().numpy())
    task = batch["task"][0] if isinstance(batch.get("task"), list) else batch.get("task")
    fig.save(f"{args.checkpoint}  |  frame {index}: \"{task}\"  |  reconstruction={cfg.reconstruction}, "
             f"grid {cfg.voxel_size}^3", args.out)
    print(f"frame {index}: {len(fig.occupied())} occupied voxels; reconstruction F1 no mask "
          f"{fig.f1((full.occupancy[0] > 0.5).numpy()):.3f}, masked {fig.f1((masked.occupancy[0] > 0.5).numpy()):.3f}; "
          f"translation error {err_cm:.1f} cm -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
