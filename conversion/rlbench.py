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

from conversion.reader import (
    SCHEMA_VERSION, SchemaError, check_schema, dataset_cameras, dataset_metadata, dataset_problems,
    write_dataset_metadata,
)
from conversion.record import FRAME_MODES, KEYFRAME_MODES, add_push_args, push, sigint_deferred
from conversion.rlbench_format import (
    CAMERAS, FPS, PERACT_CAMERAS, PERACT_SCENE_BOUNDS, RLBenchEpisode, RLBenchFormatError, find_episodes,
    load_episode,
)
from conversion.staging import (
    LockedError, TargetError, commit_staged, recover, resolve_target, root_lock, scratch_datasets_cache, stage_episode,
)
from lerobot_peract3d import schema
from lerobot_peract3d.action_codec import normalize_quaternion
from lerobot_peract3d.keyframes import find_keyframes, next_keyframe_index, peract_time, replay_frames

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
    from lerobot_peract3d.configuration_peract3d import check_scene_bounds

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
    import pyarrow.parquet as pq

    done = set()
    for f in sorted((root / "data").glob("chunk-*/file-*.parquet")):
        t = pq.read_table(f, columns=[schema.EPISODE_VARIATION_KEY, schema.EPISODE_SOURCE_INDEX_KEY]).to_pydict()
        for var, idx in zip(t[schema.EPISODE_VARIATION_KEY], t[schema.EPISODE_SOURCE_INDEX_KEY]):
            done.add((int(np.asarray(var).reshape(-1)[0]), int(np.asarray(idx).reshape(-1)[0])))
    return done


def _check_resumable(args: argparse.Namespace) -> None:
    root: Path = args.root
    try:
        check_schema(root)
    except SchemaError as e:
        raise RLBenchImportError(f"--resume: {e}") from e
    meta = dataset_metadata(root)
    if meta.get("source") != schema.SOURCE_RLBENCH or meta.get("version") != SCHEMA_VERSION:
        raise RLBenchImportError(f"--resume: {root} is a {meta.get('source')!r} dataset of schema v{meta.get('version')}, "
                           f"not an RLBench import of v{SCHEMA_VERSION}; import into a new --root")
    problems = dataset_problems(root)
    if problems:
        raise RLBenchImportError(f"--resume: {root} is inconsistent, so nothing was written:\n  - " + "\n  - ".join(problems))
    kept = (meta.get("frames"), meta.get("every"))
    if kept != (args.frames, args.every if args.frames in KEYFRAME_MODES else None):
        raise RLBenchImportError(f"--resume: {root} keeps frames {kept}; pass --frames {kept[0]}"
                           + (f" --every {kept[1]}" if kept[1] else ""))
    if list(dataset_cameras(root)) != list(args.cameras):
        raise RLBenchImportError(f"--resume: {root} holds cameras {list(dataset_cameras(root))}; pass --cameras "
                           + " ".join(dataset_cameras(root)))
    if [float(x) for x in meta.get("workspace_bounds", [])] != [float(x) for x in args.scene_bounds]:
        raise RLBenchImportError(f"--resume: {root} records scene bounds {meta.get('workspace_bounds')}; pass "
                           f"--scene-bounds with them")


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


def episode_rows(ep: RLBenchEpisode, frames: str, every: int, on_frame=None) -> list[dict]:
    """The dataset rows of one episode's kept frames, numpy in the schema's dtypes and shapes."""
    keyframes = keyframes_of(ep)
    keep = list(range(ep.num_frames)) if frames == "all" else replay_frames(ep.num_frames, keyframes, every)
    row_of = {t: i for i, t in enumerate(keep)}
    states, actions = episode_states(ep, keyframes), keyframe_actions(ep, keyframes)
    nxt = next_keyframe_index(ep.num_frames, keyframes)
    kf = set(keyframes)
    rows = []
    for t in keep:
        row = {schema.STATE_KEY: states[t], schema.ACTION_KEY: actions[int(nxt[t])],
               schema.IS_KEYFRAME_KEY: np.array([int(t in kf)], np.int64),
               schema.NEXT_KEYFRAME_KEY: np.array([row_of[int(nxt[t])]], np.int64),
               schema.EPISODE_SOURCE_INDEX_KEY: np.array([ep.source.index], np.int64),
               schema.EPISODE_VARIATION_KEY: np.array([ep.variation], np.int64),
               "task": ep.descriptions[0]}
        for cam in ep.cameras:
            k, cam_to_world = ep.calibration(cam, t)
            row[schema.rgb_key(cam)] = ep.rgb(cam, t)
            row[schema.depth_key(cam)] = ep.depth(cam, t)
            row[schema.intrinsics_key(cam)] = k.reshape(9).astype(np.float32)
            row[schema.extrinsics_key(cam)] = cam_to_world.reshape(16).astype(np.float32)
        rows.append(row)
        if on_frame is not None:
            on_frame()
    return rows


def dataset_metadata_for(args: argparse.Namespace) -> dict:
    return {"source": schema.SOURCE_RLBENCH, "frames": args.frames,
            "every": args.every if args.frames in KEYFRAME_MODES else None,
            "workspace_bounds": [float(x) for x in args.scene_bounds], "cameras": list(args.cameras),
            "rgb_video": False, "depth_unit": "m", "fps": FPS, "src": str(args.src),
            "extrinsics": schema.EXTRINSICS_CONVENTION, "intrinsics": schema.INTRINSICS_CONVENTION}


def import_episodes(args: argparse.Namespace) -> dict:
    check_args(args)
    sources = find_episodes(args.src)
    if args.episodes is not None:
        unknown = sorted(set(args.episodes) - {s.index for s in sources})
        if unknown:
            raise RLBenchImportError(f"--episodes {unknown}: no such episode under {args.src} "
                               f"(have {sorted({s.index for s in sources})})")
        sources = [s for s in sources if s.index in set(args.episodes)]
    try:
        with root_lock(args.root), scratch_datasets_cache():
            for line in recover(args.root, args.repo_id):
                print(f"recovered {args.root}: {line}", file=sys.stderr)
            done = set()
            if args.resume:
                _check_resumable(args)
                done = _imported_episodes(args.root)
            return _import(args, sources, done)
    except LockedError as e:
        raise RLBenchImportError(str(e)) from None


def _import(args: argparse.Namespace, sources, done: set[tuple[int, int]]) -> dict:
    start = time.perf_counter()
    episodes = [load_episode(s, args.cameras) for s in sources]  # every episode checked before any is written
    todo = [ep for ep in episodes if (ep.variation, ep.source.index) not in done]
    sizes = {cam: {ep.image_sizes[cam] for ep in todo} for cam in args.cameras}
    mixed = {cam: sorted(s) for cam, s in sizes.items() if len(s) > 1}
    if mixed:
        raise RLBenchImportError(f"the episodes' images differ in size per camera {mixed}: import them into separate datasets")
    if args.resume and todo:
        held = dataset_cameras(args.root)
        for cam, s in sizes.items():
            if s and s != {held[cam]}:
                raise RLBenchImportError(f"--resume: {args.root} holds {cam} images of {held[cam]}, the new episodes {s}")
    n_frames = sum(len(replay_frames(ep.num_frames, keyframes_of(ep), args.every)) if args.frames == "keyframes"
                   else ep.num_frames for ep in todo)
    bar = tqdm(total=n_frames, desc="frames", unit="frame")
    frames = 0
    seconds = {"check": time.perf_counter() - start, "read": 0.0, "write": 0.0, "merge": 0.0}
    try:
        for i, ep in enumerate(todo):
            t0 = time.perf_counter()
            rows = episode_rows(ep, args.frames, args.every, on_frame=lambda: bar.update(1))
            cams = {cam: ep.image_sizes[cam] for cam in args.cameras}
            t1 = time.perf_counter()
            seconds["read"] += t1 - t0
            with sigint_deferred():
                frames += stage_episode(
                    args.root, args.repo_id, i, rows,
                    features=schema.dataset_features(False, args.frames, args.every, cameras=cams,
                                                     scene_bounds=args.scene_bounds, source=schema.SOURCE_RLBENCH),
                    fps=FPS, robot_type="panda", use_videos=False,
                    write_metadata=lambda work: write_dataset_metadata(work, dataset_metadata_for(args)))
            seconds["write"] += time.perf_counter() - t1
    except BaseException:
        bar.close()
        with sigint_deferred():
            commit_staged(args.root, args.repo_id)
        raise
    bar.close()
    t0 = time.perf_counter()
    with sigint_deferred():
        commit_staged(args.root, args.repo_id)
    seconds["merge"] = time.perf_counter() - t0
    total = time.perf_counter() - start
    skipped = len(episodes) - len(todo)
    print(f"imported {len(todo)} episodes ({skipped} already in the dataset), {frames} frames, {total:.1f} s, "
          f"{frames / max(total, 1e-9):.1f} frames/s -> {args.root}\n  where the time went: "
          + ", ".join(f"{k} {v:.1f} s" for k, v in seconds.items())
          + " (check: pickles and PNG headers; read: PNG decoding; write: LeRobot's writer; merge: its packing)")
    if args.push_to_hub:
        push(args.repo_id, args.root, private=args.private)
    return {"episodes": len(todo), "skipped": skipped, "frames": frames, "seconds": round(total, 1),
            "phases_s": {k: round(v, 2) for k, v in seconds.items()}, "root": str(args.root)}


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
    return 0


if __name__ == "__main__":
    sys.exit(main())
