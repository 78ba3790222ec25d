"""Draw what the policy will see in one recorded frame: the fused, coloured point cloud of all cameras inside
the workspace bounds, with the next keyframe's gripper pose marked.

    python -m conversion.inspect data/open_drawer --episode 0 --frame 40 --out view.png
    python -m conversion.inspect data/open_drawer --episode 0 --rerun episode0.rrd   # then: rerun episode0.rrd

`--rerun` (the `viz` extra) logs the whole episode for rerun's viewer instead: per frame the fused cloud, every
camera as its pose and pinhole with its RGB and depth (so the viewer draws the frusta where the cloud came
from), the gripper now and the next keyframe's grip pose. LeRobot's `lerobot-dataset-viz` shows the images only.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation


def fused_cloud(item: dict, bounds) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) world points and (N, 3) colours in [0, 1] from every camera, cropped to `bounds`: what the
    policy's own reader (observation.batch_to_points) makes of the frame."""
    from lerobot_peract3d.configuration_peract3d import PerAct3DConfig
    from lerobot_peract3d.observation import batch_to_points

    obs = batch_to_points(item, PerAct3DConfig(device="cpu", scene_bounds=list(bounds), depth_unit="m"))
    pts, cols = obs.points[0], (obs.colors[0] + 1) / 2
    lo, hi = torch.tensor(bounds[:3]), torch.tensor(bounds[3:])
    keep = obs.valid[0] & ((pts >= lo) & (pts < hi)).all(-1)
    return pts[keep].numpy(), cols[keep].clamp(0, 1).numpy()


def log_episode_to_rerun(ds, bounds, path: Path, episode: int, stride: int = 1) -> int:
    """Log every `stride`-th frame of `ds` (one episode) to the .rrd file `path`; returns the frames logged."""
    try:
        import rerun as rr
    except ImportError as e:
        raise SystemExit("error: --rerun needs rerun-sdk: pip install 'lerobot-policy-peract3d[viz]'") from e
    from lerobot_peract3d import schema
    from lerobot_peract3d.geometry import as_matrices

    rec = rr.RecordingStream("peract3d_inspect", recording_id=f"episode_{episode}")
    rec.save(str(path))
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    lo, hi = np.asarray(bounds[:3]), np.asarray(bounds[3:])
    rec.log("world/workspace", rr.Boxes3D(centers=[(lo + hi) / 2], sizes=[hi - lo]), static=True)
    frames = range(0, ds.num_frames, stride)
    for i in frames:
        item = ds[i]
        rec.set_time("frame_index", sequence=int(item["frame_index"]))
        pts, cols = fused_cloud(item, bounds)
        rec.log("world/cloud", rr.Points3D(pts, colors=cols, radii=0.002))
        for cam in schema.rgbd_cameras(item):
            k = as_matrices(item[schema.intrinsics_key(cam)], 3, schema.intrinsics_key(cam))[0].numpy()
            cam_to_world = as_matrices(item[schema.extrinsics_key(cam)], 4, schema.extrinsics_key(cam))[0].numpy()
            rgb = (item[schema.rgb_key(cam)].permute(1, 2, 0).clamp(0, 1).numpy() * 255).astype(np.uint8)  # (H, W, 3)
            depth = item[schema.depth_key(cam)].reshape(rgb.shape[:2]).numpy()  # (H, W) metres
            rec.log(f"world/{cam}", rr.Transform3D(translation=cam_to_world[:3, 3], mat3x3=cam_to_world[:3, :3]))
            rec.log(f"world/{cam}/image", rr.Pinhole(image_from_camera=k, width=rgb.shape[1], height=rgb.shape[0],
                                                     camera_xyz=rr.ViewCoordinates.RDF))  # OpenCV axes
            rec.log(f"world/{cam}/image/rgb", rr.Image(rgb))
            rec.log(f"world/{cam}/image/depth", rr.DepthImage(depth, meter=1.0))
        state = item[schema.STATE_KEY].numpy()
        if schema.ACTION_KEY in item:  # an unlabeled dataset has none
            action = item[schema.ACTION_KEY].numpy()
            axes = Rotation.from_quat(action[3:7]).as_matrix().T * 0.08  # (3, 3) rows: the grip frame's x, y, z
            rec.log("world/next_keyframe", rr.Arrows3D(origins=np.repeat(action[None, :3], 3, 0), vectors=axes,
                                                        colors=[(255, 0, 0), (0, 255, 0), (0, 0, 255)]))
        rec.log("world/gripper_now", rr.Points3D(state[None, :3], colors=[(255, 165, 0)], radii=0.01))
    rec.flush()
    return len(frames)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m conversion.inspect", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("root", type=Path, help="dataset folder written by conversion.record")
    ap.add_argument("--episode", type=int, default=0)
    ap.add_argument("--frame", type=int, default=0, help="frame index within the episode")
    ap.add_argument("--out", type=Path, default=Path("view.png"))
    ap.add_argument("--rerun", type=Path, default=None, metavar="FILE.rrd",
                    help="log the whole episode for rerun's viewer (fused cloud, camera poses) instead of a picture")
    ap.add_argument("--stride", type=int, default=1, help="with --rerun: log every this many frames")
    args = ap.parse_args(argv)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from conversion.dataset_format import SchemaError, dataset_metadata
    from conversion.reader import open_dataset

    info_path = args.root / "meta" / "info.json"
    if not info_path.is_file():
        print(f"error: no LeRobot dataset at {args.root} ({info_path} is missing)", file=sys.stderr)
        return 2
    try:
        ds = open_dataset(f"local/{args.root.name}", root=args.root, episodes=[args.episode])
    except SchemaError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.rerun is not None:
        n = log_episode_to_rerun(ds, dataset_metadata(args.root)["workspace_bounds"], args.rerun, args.episode,
                                 max(1, args.stride))
        print(f"wrote {args.rerun} ({n} frames of episode {args.episode}): rerun {args.rerun}")
        return 0
    if not 0 <= args.frame < ds.num_frames:
        print(f"error: episode {args.episode} has {ds.num_frames} frames; --frame {args.frame} is out of range",
              file=sys.stderr)
        return 2
    item = ds[args.frame]
    bounds = dataset_metadata(args.root)["workspace_bounds"]
    pts, cols = fused_cloud(item, bounds)
    from lerobot_peract3d import schema

    action = item[schema.ACTION_KEY].numpy() if schema.ACTION_KEY in item else None  # None: unlabeled
    state = item[schema.STATE_KEY].numpy()

    fig = plt.figure(figsize=(9, 8))
    ax = fig.add_subplot(projection="3d")
    ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], c=cols, s=1.5, depthshade=False, alpha=0.5)
    if action is not None:
        rot = Rotation.from_quat(action[3:7]).as_matrix()
        for axis, colour in zip(range(3), ("r", "g", "b")):  # the next keyframe's grip-site frame
            ax.quiver(*action[:3], *(0.08 * rot[:, axis]), color=colour, linewidth=2.5)
        ax.scatter(*action[:3], color="magenta", s=300, marker="*", depthshade=False, zorder=10,
                   label="next keyframe gripper")
    ax.scatter(*state[:3], color="orange", s=120, marker="o", depthshade=False, zorder=10, label="gripper now")
    ax.set_xlim(bounds[0], bounds[3]); ax.set_ylim(bounds[1], bounds[4]); ax.set_zlim(bounds[2], bounds[5])
    ax.set_xlabel("x (m)"); ax.set_ylabel("y (m)"); ax.set_zlabel("z (m)")
    ax.view_init(elev=35, azim=-150)
    ax.set_title(f"{item['task']}: episode {args.episode}, frame {args.frame}, {len(pts)} points in bounds\n"
                 + ("unlabeled: no action" if action is None else
                    f"next keyframe: gripper {'open' if action[7] > 0.5 else 'closed'}"))
    ax.legend(loc="upper left")
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
