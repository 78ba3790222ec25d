"""Record scripted expert demos of a simulated world into a LeRobotDataset v3 (RGB, metric depth, calibration,
keyframes).

    python -m conversion.record --world drawer --repo-id local/open_drawer --root data/open_drawer --episodes 10 \\
        --condition open_drawer --drawer random --seed 0 [--frames keyframes --every 10]
    python -m conversion.record --world libero --repo-id local/libero_goal --root data/libero_goal --episodes 5 \\
        --suite libero_goal --task all --seed 0 --frames keyframes --every 10
    python -m conversion.record --world drawer --unlabeled --poses 5 --repo-id local/drawer_unlabeled \\
        --root data/drawer_unlabeled --episodes 200 --seed 20000     # frames for pretraining: no expert, no actions

With --unlabeled no expert runs: each episode is a placement with the arm moved to --poses sampled poses
(sim/explore.py), one frame at the start and one at rest at each pose, and the dataset has no action column.
Otherwise only successful demos are saved; failed attempts are counted and reported. Episodes come in groups (the drawer
world: one; LIBERO: one per task, `--episodes` each), each group's seeds counting up from `--seed`. Each episode
is simulated in memory, its kept frames rendered from the simulator's saved states, staged as its own small
dataset and committed into --root with LeRobot's packing at the end of the run (conversion/write_path.py): a
kill at any instant loses no finished episode, and `--resume` continues each group from its next seed after
checking the dataset's files. SIGINT is deferred while an episode is written, then commits and exits.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from conversion.write_path import (
    FRAME_MODES, KEYFRAME_MODES, DatasetSpec, DatasetWriter, KeptFrames, TargetError, add_push_args, camera_columns,
    dataset_metadata_for, episode_rows, push, resolve_target, unlabeled_rows,
)
from lerobot_peract3d import schema

MAX_ATTEMPTS_PER_EPISODE = 5
# --world -> the world's recording (sim.recording.WorldRecording), imported only when asked for
WORLDS = {"drawer": "lerobot_peract3d.sim.drawer.recording:DrawerRecording",
          "libero": "lerobot_peract3d.sim.libero.recording:LiberoRecording"}


class RecordError(TargetError):
    """Bad arguments or an incompatible dataset: the message says which."""


def world_recording_class(world: str):
    if world not in WORLDS:
        raise RecordError(f"--world {world!r} is unknown; expected one of {tuple(WORLDS)}")
    module, name = WORLDS[world].split(":")
    return getattr(importlib.import_module(module), name)


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m conversion.record", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--world", default="drawer", help=f"the simulated world: {', '.join(WORLDS)}")
    ap.add_argument("--repo-id", required=True, help="dataset id, e.g. local/open_drawer or user/name for the Hub")
    ap.add_argument("--root", type=Path, default=None,
                    help="dataset folder (must not exist unless --resume); default $HF_LEROBOT_HOME/<repo-id>")
    ap.add_argument("--episodes", type=int, default=10, help="successful demos to add (per task, in LIBERO)")
    ap.add_argument("--seed", type=int, default=0, help="first episode seed (each attempt uses the next one)")
    ap.add_argument("--resume", action="store_true", help="append to the dataset at --root")
    ap.add_argument("--frames", choices=FRAME_MODES, default="all",
                    help="all: every control step; keyframes: PerAct's replay, the keyframes plus every --every-th "
                         "frame; keyframes-en-route: the same without the replay frames that already hold their "
                         "next keyframe's pose and gripper (a 'stay' action)")
    ap.add_argument("--every", type=int, default=10,
                    help="with --frames keyframes(-en-route): also keep every N-th frame (PerAct's demo augmentation)")
    ap.add_argument("--video", action="store_true", help="store RGB as video (depth stays lossless float32 images)")
    ap.add_argument("--unlabeled", action="store_true",
                    help="no expert: each episode is a placement with the arm at --poses sampled poses, and the "
                         "dataset has no action (for reconstruction pretraining)")
    ap.add_argument("--poses", type=int, default=5, help="with --unlabeled: sampled arm poses per placement")
    add_push_args(ap)
    world_flags = {}
    for world in WORLDS:
        group = ap.add_argument_group(f"--world {world}")
        world_recording_class(world).add_arguments(group)
        world_flags[world] = {a.dest: a.option_strings[0] for a in group._group_actions}
    args = ap.parse_args(argv)
    args.world_flags = world_flags
    return args


def check_args(args: argparse.Namespace):
    """The world's recording for these arguments, once every argument is checked; the root is resolved."""
    recording_class = world_recording_class(args.world)
    for world, flags in args.world_flags.items():  # a world's options default to None: given means asked for
        given = [flag for dest, flag in flags.items() if world != args.world and getattr(args, dest) is not None]
        if given:
            raise RecordError(f"{', '.join(given)} is for --world {world}, not --world {args.world}")
    try:
        recording = recording_class(args)
    except ValueError as e:
        raise RecordError(str(e)) from None
    if args.episodes < 1:
        raise RecordError(f"--episodes must be at least 1, got {args.episodes}")
    if not 0 <= args.seed < schema.EVAL_SEED_OFFSET:
        raise RecordError(f"--seed must be in [0, {schema.EVAL_SEED_OFFSET}): seeds from {schema.EVAL_SEED_OFFSET} on are evaluation's")
    if args.every < 1:
        raise RecordError(f"--every must be at least 1, got {args.every}")
    if args.unlabeled and args.frames != "all":
        raise RecordError(f"--frames {args.frames} selects an expert demo's frames; --unlabeled keeps one frame per "
                          f"pose and has no keyframes: drop --frames")
    if args.poses < 1:
        raise RecordError(f"--poses must be at least 1, got {args.poses}")
    args.root = resolve_target(args.repo_id, args.root, args.resume)
    return recording


def kept_frames(demo, frames: str, every: int) -> KeptFrames:
    """The frames of a demo to store (write_path.KeptFrames.select).

    Evaluation observes the arm at rest at a keyframe; with all frames, ~95% of the rows are mid-motion and the
    settled rows just before a keyframe look like the keyframe itself but target it instead of the next one.
    """
    arrived = demo.arrived_frames() if frames == "keyframes-en-route" else None
    return KeptFrames.select(demo.num_frames, demo.keyframes, frames, every, arrived)


def dataset_spec(args: argparse.Namespace, recording) -> DatasetSpec:
    frames = schema.UNLABELED_FRAMES if args.unlabeled else args.frames
    every = args.every if frames in KEYFRAME_MODES else None
    features = schema.dataset_features(args.video, frames, every, cameras=recording.camera_sizes(),
                                       scene_bounds=recording.scene_bounds, source=recording.source)
    extra, must_match = recording.metadata(), recording.resume_must_match()
    if args.unlabeled:
        extra, must_match = {**extra, "poses_per_scene": args.poses}, {**must_match, "poses_per_scene": "--poses"}
    metadata = dataset_metadata_for(recording.source, frames, every, recording.cameras, recording.scene_bounds,
                                    args.video, **extra)
    return DatasetSpec(repo_id=args.repo_id, root=args.root, features=features, fps=schema.FPS,
                       robot_type=recording.robot_type, use_videos=args.video, metadata=metadata,
                       resume_must_match=must_match)


def demo_rows(demo, kept: KeptFrames, frames: dict, labels: dict[str, int]) -> list[dict]:
    """The dataset rows of one demo's kept frames (rendered `frames`: t -> camera -> CameraFrame)."""
    actions = demo.frame_actions()

    def columns(t: int) -> dict:
        row = {schema.STATE_KEY: demo.states[t], schema.ACTION_KEY: actions[t],
               schema.CONTROLLER_KEY: demo.commands[t].astype(np.float32),
               schema.SIM_TIME_KEY: np.array([t / schema.FPS], np.float32)}
        return {**row, **rendered_columns(frames[t])}

    return episode_rows(kept, demo.instruction, columns, labels)


def rendered_columns(cameras: dict) -> dict:
    """One frame's camera columns from its rendering (camera -> CameraFrame)."""
    row = {}
    for cam, f in cameras.items():
        row.update(camera_columns(cam, f.rgb, f.depth, f.intrinsics, f.extrinsics))
    return row


def exploration_rows(exploration, frames: dict, labels: dict[str, int]) -> list[dict]:
    """The dataset rows of one placement's unlabeled frames (sim.explore.Exploration): no action, no keyframes."""
    def columns(i: int) -> dict:
        return {schema.STATE_KEY: exploration.states[i], schema.SIM_TIME_KEY: exploration.sim_time_s[i:i + 1],
                **rendered_columns(frames[i])}

    return unlabeled_rows(list(range(exploration.num_frames)), exploration.instruction, columns, labels)


def record(args: argparse.Namespace) -> dict:
    recording = check_args(args)
    start = time.perf_counter()
    with DatasetWriter(dataset_spec(args, recording), resume=args.resume) as writer:
        done = recorded_seeds(args.root, recording.groups()) if args.resume else {}
        attempts, failed = _record(args, recording, writer, done)
    seconds = time.perf_counter() - start
    kind = "unlabeled placements (no expert)" if args.unlabeled else f"episodes ({attempts} expert attempts, {failed} failed)"
    print(f"recorded {writer.episodes} {kind}, {writer.frames} "
          f"frames, {seconds:.1f} s, {writer.frames / max(seconds, 1e-9):.1f} frames/s -> {args.root}")
    return {"episodes": writer.episodes, "attempts": attempts, "failed": failed, "frames": writer.frames,
            "seconds": round(seconds, 1), "root": str(args.root)}


def recorded_seeds(root: Path, groups: dict[str, dict[str, int]]) -> dict[str, list[int]]:
    """Group -> the seeds of its episodes in the dataset (a group's labels select its rows)."""
    from conversion.dataset_format import episode_labels

    keys = sorted({schema.EPISODE_SEED_KEY, *(k for labels in groups.values() for k in labels)})
    done: dict[str, set[int]] = {name: set() for name in groups}
    for row in episode_labels(root, keys):
        for name, labels in groups.items():
            if all(row[k] == v for k, v in labels.items()):
                done[name].add(row[schema.EPISODE_SEED_KEY])
    return {name: sorted(seeds) for name, seeds in done.items()}


def interrupted(e: BaseException) -> bool:
    """SIGINT, also where it lands inside compiled code (robosuite's numba kernels), which CPython then reports as a
    SystemError caused by the KeyboardInterrupt."""
    return isinstance(e, KeyboardInterrupt) or isinstance(e.__cause__ or e.__context__, KeyboardInterrupt)


def _record(args: argparse.Namespace, recording, writer: DatasetWriter, done: dict[str, list[int]]) -> tuple[int, int]:
    """Record each group's episodes; returns (expert attempts, failed attempts)."""
    from lerobot_peract3d.sim.demo import record_demo, render_demo_frames
    from lerobot_peract3d.sim.explore import explore

    groups = recording.groups()
    world = None
    attempts = failed = 0
    bar = tqdm(total=args.episodes * len(groups), desc="episodes", unit="ep")
    try:
        for group in groups:
            seed = max([args.seed - 1, *done.get(group, [])]) + 1
            recorded = group_attempts = 0
            while recorded < args.episodes:
                if group_attempts >= args.episodes * MAX_ATTEMPTS_PER_EPISODE:
                    raise RuntimeError(f"the expert failed {group_attempts - recorded} of {group_attempts} attempts "
                                       f"of {group}; giving up")
                episode = recording.episode(group, seed)
                world = world or recording.make_world(episode)
                if args.unlabeled:
                    exploration = explore(world, episode, seed, args.poses)
                    frames = render_demo_frames(world, exploration, range(exploration.num_frames))
                    writer.write(exploration_rows(exploration, frames, recording.labels(episode)))
                    seed += 1
                    recorded += 1
                    bar.update(1)
                    continue
                demo = record_demo(world, episode, recording.expert(episode))
                attempts += 1
                group_attempts += 1
                seed += 1
                if not demo.success:
                    failed += 1
                    bar.set_postfix(failed=failed)
                    continue
                kept = kept_frames(demo, args.frames, args.every)
                rows = demo_rows(demo, kept, render_demo_frames(world, demo, kept.frames), recording.labels(episode))
                writer.write(rows)
                recorded += 1
                bar.update(1)
    except (KeyboardInterrupt, SystemError) as e:
        if not interrupted(e):
            raise
        bar.close()
        print(f"\ninterrupted: {writer.episodes} finished episodes are saved; continue with --resume", file=sys.stderr)
        if not isinstance(e, KeyboardInterrupt):
            raise KeyboardInterrupt from e
        raise
    finally:
        bar.close()
        if world is not None:
            world.close()
    return attempts, failed


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        record(args)
    except TargetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    if args.push_to_hub:
        push(args.repo_id, args.root, private=args.private)
    return 0


if __name__ == "__main__":
    sys.exit(main())
