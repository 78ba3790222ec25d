"""Import RLBench / PerAct demos into a peract3d LeRobotDataset v3 (RGB, metric depth, calibration, keyframes).

    python -m conversion.rlbench --src <task>/all_variations/episodes --repo-id local/rlbench_open_drawer \\
        --root data/rlbench_open_drawer [--cameras front left_shoulder right_shoulder wrist] \\
        [--frames all|keyframes --every 10] [--episodes 0 1 2] [--resume] [--push-to-hub]

The dataset has the recorder's schema (source "rlbench"): per camera RGB, float32 depth in metres and per-frame
OpenCV intrinsics and camera-to-world extrinsics; the state and next-keyframe action as PerAct forms them
(keyframes by PerAct's rule, ignore_collision from the frame before the keyframe); the instruction as the
frame's task; and the scene bounds (PerAct's by default), which `lerobot-train --policy.type=peract3d` takes.
Every selected episode is read and checked before anything is written; each is then staged and committed with
the recorder's kill-safe write path, so an interrupted import loses no finished episode (`--resume` continues).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from conversion.dataset_format import dataset_cameras, episode_labels
from conversion.rlbench_format import (
    CAMERAS, FPS, PERACT_CAMERAS, PERACT_SCENE_BOUNDS, RLBenchEpisode, RLBenchFormatError, find_episodes,
    load_episode,
)
from conversion.write_path import (
    FRAME_MODES, DatasetSpec, DatasetWriter, KeptFrames, TargetError, add_push_args, camera_columns,
    dataset_metadata_for, episode_rows, push, resolve_target,
)
from lerobot_peract3d import schema
from lerobot_peract3d.action_codec import normalize_quaternion
from lerobot_peract3d.keyframes import find_keyframes, peract_time
from lerobot_peract3d.schema import check_scene_bounds

IMPORT_FRAME_MODES = FRAME_MODES[:2]  # all | keyframes ("en route" needs the recorder's arrival test)


class RLBenchImportError(TargetError):
    """Bad arguments or an incompatible target dataset: the message says which."""


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m conversion.rlbench", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--src", type=Path, required=True,
                    help="an episodes folder (<task>/all_variations/episodes or <task>/variationK/episodes) or a "
                         "task folder holding them")
    ap.add_argument("--repo-id", required=True, help="dataset id, e.g. local/rlbench_open_drawer")
    ap.add_argument("--root", type=Path, default=None,
                    help="dataset folder (must not exist unless --resume); default $HF_LEROBOT_HOME/<repo-id>")
    ap.add_argument("--cameras", nargs="+", default=list(PERACT_CAMERAS),
                    help=f"cameras to import, of {', '.join(CAMERAS)} (default PerAct's four)")
    ap.add_argument("--frames", choices=IMPORT_FRAME_MODES, default="all",
                    help="all: every frame; keyframes: PerAct's replay, the keyframes plus every --every-th frame")
    ap.add_argument("--every", type=int, default=10, help="with --frames keyframes: also keep every N-th frame")
    ap.add_argument("--episodes", type=int, nargs="+", default=None,
                    help="episode numbers to import (the N of episodeN; default all)")
    ap.add_argument("--scene-bounds", type=float, nargs=6, default=list(PERACT_SCENE_BOUNDS),
                    metavar=("X_MIN", "Y_MIN", "Z_MIN", "X_MAX", "Y_MAX", "Z_MAX"),
                    help="the workspace the dataset records for the policy, world metres (default PerAct's)")
    ap.add_argument("--resume", action="store_true", help="add the episodes --root does not hold yet")
    add_push_args(ap)
    return ap.parse_args(argv)


def check_args(args: argparse.Namespace) -> None:
    unknown = [c for c in args.cameras if c not in CAMERAS]
    if unknown or len(set(args.cameras)) != len(args.cameras):
        raise RLBenchImportError(f"--cameras {args.cameras}: each must be one of {CAMERAS}, once")
    if args.every < 1:
        raise RLBenchImportError(f"--every must be at least 1, got {args.every}")
    try:
        check_scene_bounds(args.scene_bounds, "--scene-bounds")
    except ValueError as e:
        raise RLBenchImportError(str(e)) from None
    args.root = resolve_target(args.repo_id, args.root, args.resume)


def _imported_episodes(root: Path) -> set[tuple[int, int]]:
    """(variation, episode number) of the episodes already in `root`."""
    keys = [schema.EPISODE_VARIATION_KEY, schema.EPISODE_SOURCE_INDEX_KEY]
    return {(r[keys[0]], r[keys[1]]) for r in episode_labels(root, keys)}


def keyframes_of(ep: RLBenchEpisode) -> list[int]:
    """PerAct's keyframes of an RLBench demo (its rule as PerAct applies it: no pose merging)."""
    return find_keyframes(ep.joint_velocities, ep.gripper_open)


def episode_states(ep: RLBenchEpisode, keyframes: list[int]) -> np.ndarray:
    """(T, 11) observation.state in the schema's layout: tip pose, gripper open, the finger joints with the
    schema's signs (left >= 0, right <= 0) and PerAct's time input."""
    reached = np.searchsorted(np.asarray(keyframes), np.arange(ep.num_frames), side="right")
    quat = normalize_quaternion(ep.gripper_pose[:, 3:7])
    fingers = ep.finger_joints * np.array([1.0, -1.0])
    return np.concatenate([ep.gripper_pose[:, :3], quat, ep.gripper_open[:, None], fingers,
                           peract_time(reached)[:, None]], axis=1).astype(np.float32)


def keyframe_actions(ep: RLBenchEpisode, keyframes: list[int]) -> dict[int, np.ndarray]:
    """Keyframe -> its 9-D action as PerAct takes it: the keyframe's tip pose (unit quaternion, w >= 0) and
    gripper state, and the ignore-collision flag of the frame before it."""
    out = {}
    for k in keyframes:
        quat = normalize_quaternion(ep.gripper_pose[k:k + 1, 3:7])[0]
        out[k] = np.concatenate([ep.gripper_pose[k, :3], quat, [ep.gripper_open[k]],
                                 [ep.ignore_collisions[max(0, k - 1)]]]).astype(np.float32)
    return out


def frame_rows(ep: RLBenchEpisode, keyframes: list[int], kept: KeptFrames, on_frame=None) -> list[dict]:
    """The dataset rows of one episode's kept frames, numpy in the schema's dtypes and shapes."""
    states, actions = episode_states(ep, keyframes), keyframe_actions(ep, keyframes)
    next_frame = dict(zip(kept.frames, kept.next_frame))

    def columns(t: int) -> dict:
        row = {schema.STATE_KEY: states[t], schema.ACTION_KEY: actions[next_frame[t]]}
        for cam in ep.cameras:
            k, cam_to_world = ep.calibration(cam, t)
            row.update(camera_columns(cam, ep.rgb(cam, t), ep.depth(cam, t), k, cam_to_world))
        return row

    labels = {schema.EPISODE_SOURCE_INDEX_KEY: ep.source.index, schema.EPISODE_VARIATION_KEY: ep.variation}
    return episode_rows(kept, ep.descriptions[0], columns, labels, on_frame)


def dataset_spec(args: argparse.Namespace, cameras: dict[str, tuple[int, int]]) -> DatasetSpec:
    every = args.every if args.frames == "keyframes" else None
    return DatasetSpec(
        repo_id=args.repo_id, root=args.root, fps=FPS, robot_type="panda", use_videos=False,
        features=schema.dataset_features(False, args.frames, every, cameras=cameras, scene_bounds=args.scene_bounds,
                                         source=schema.SOURCE_RLBENCH),
        metadata=dataset_metadata_for(schema.SOURCE_RLBENCH, args.frames, every, args.cameras, args.scene_bounds,
                                      False, fps=FPS, src=str(args.src)),
        resume_must_match={"cameras": "--cameras", "workspace_bounds": "--scene-bounds"})


def import_episodes(args: argparse.Namespace) -> dict:
    check_args(args)
    sources = find_episodes(args.src)
    if args.episodes is not None:
        unknown = sorted(set(args.episodes) - {s.index for s in sources})
        if unknown:
            raise RLBenchImportError(f"--episodes {unknown}: no such episode under {args.src} "
                                     f"(have {sorted({s.index for s in sources})})")
        sources = [s for s in sources if s.index in set(args.episodes)]
    start = time.perf_counter()
    episodes = [load_episode(s, args.cameras) for s in sources]  # every episode checked before any is written
    check_seconds = time.perf_counter() - start
    cameras = _camera_sizes(episodes, args.cameras)
    with DatasetWriter(dataset_spec(args, cameras), resume=args.resume) as writer:
        done = _imported_episodes(args.root) if args.resume else set()
        todo = [ep for ep in episodes if (ep.variation, ep.source.index) not in done]
        if args.resume and todo:
            held = dataset_cameras(args.root)
            other = {cam: size for cam, size in cameras.items() if held.get(cam) != size}
            if other:
                raise RLBenchImportError(f"--resume: {args.root} holds images of {held}, the new episodes {other}")
        read_seconds = _write(args, todo, writer)
    total = time.perf_counter() - start
    seconds = {"check": check_seconds, "read": read_seconds, **writer.seconds}
    skipped = len(episodes) - len(todo)
    print(f"imported {len(todo)} episodes ({skipped} already in the dataset), {writer.frames} frames, {total:.1f} s, "
          f"{writer.frames / max(total, 1e-9):.1f} frames/s -> {args.root}\n  where the time went: "
          + ", ".join(f"{k} {v:.1f} s" for k, v in seconds.items())
          + " (check: pickles and PNG headers; setup: importing LeRobot's writer, the lock and recovery; "
            "read: PNG decoding; write: LeRobot's writer; merge: its packing)")
    return {"episodes": len(todo), "skipped": skipped, "frames": writer.frames, "seconds": round(total, 1),
            "phases_s": {k: round(v, 2) for k, v in seconds.items()}, "root": str(args.root)}


def _camera_sizes(episodes: list[RLBenchEpisode], cameras: list[str]) -> dict[str, tuple[int, int]]:
    """Camera -> its one image size over the episodes (a dataset holds one size per camera)."""
    sizes = {cam: {ep.image_sizes[cam] for ep in episodes} for cam in cameras}
    mixed = {cam: sorted(s) for cam, s in sizes.items() if len(s) > 1}
    if mixed:
        raise RLBenchImportError(f"the episodes' images differ in size per camera {mixed}: import them into separate datasets")
    return {cam: next(iter(s)) for cam, s in sizes.items() if s}


def _write(args: argparse.Namespace, todo: list[RLBenchEpisode], writer: DatasetWriter) -> float:
    """Decode and stage every episode to import; returns the seconds spent decoding."""
    keyframes = [keyframes_of(ep) for ep in todo]
    kept = [KeptFrames.select(ep.num_frames, kf, args.frames, args.every) for ep, kf in zip(todo, keyframes)]
    bar = tqdm(total=sum(len(k.frames) for k in kept), desc="frames", unit="frame")
    read = 0.0
    try:
        for ep, kf, k in zip(todo, keyframes, kept):
            t0 = time.perf_counter()
            rows = frame_rows(ep, kf, k, on_frame=lambda: bar.update(1))
            read += time.perf_counter() - t0
            writer.write(rows)
    finally:
        bar.close()
    return read


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        import_episodes(args)
    except (TargetError, RLBenchFormatError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("\ninterrupted: the finished episodes are saved; continue with --resume", file=sys.stderr)
        return 130
    if args.push_to_hub:
        push(args.repo_id, args.root, private=args.private)
    return 0


if __name__ == "__main__":
    sys.exit(main())
