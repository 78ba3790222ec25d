"""Record scripted drawer-opening demos into a LeRobotDataset v3 (RGB, metric depth, calibration, keyframes).

    python -m conversion.record --repo-id local/open_drawer --root data/open_drawer --episodes 10 \\
        --condition open_drawer --drawer random --seed 0 [--frames keyframes --every 10]

Only successful demos are saved; failed attempts are counted and reported. Each episode is simulated in memory,
staged as its own small dataset and committed into --root with LeRobot's packing at the end of the run
(conversion/staging.py): a kill at any instant loses no finished episode, and `--resume` continues from the next
seed after checking the dataset's files. SIGINT is deferred while an episode is written, then commits and exits.
"""

from __future__ import annotations

import argparse
import signal
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from tqdm import tqdm

from conversion.reader import (
    SCHEMA_VERSION, SchemaError, check_schema, dataset_metadata, dataset_problems, frame_selection, recorded_seeds,
    write_dataset_metadata,
)
from conversion.staging import (
    LockedError, TargetError, commit_staged, recover, resolve_target, root_lock, scratch_datasets_cache, stage_episode,
)
from lerobot_peract3d import schema
from lerobot_peract3d.keyframes import next_keyframe_index, replay_frames

MAX_ATTEMPTS_PER_EPISODE = 5
FRAME_MODES = ("all", "keyframes", "keyframes-en-route")
KEYFRAME_MODES = FRAME_MODES[1:]  # the modes that keep every --every-th frame


class RecordError(TargetError):
    """Bad arguments or an incompatible dataset: the message says which."""


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m conversion.record", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repo-id", required=True, help="dataset id, e.g. local/open_drawer or user/name for the Hub")
    ap.add_argument("--root", type=Path, default=None,
                    help="dataset folder (must not exist unless --resume); default $HF_LEROBOT_HOME/<repo-id>")
    ap.add_argument("--episodes", type=int, default=10, help="successful demos to add")
    ap.add_argument("--condition", default="open_drawer", help=f"one of {', '.join(schema.CONDITIONS)}")
    ap.add_argument("--drawer", default="random",
                    help="top, middle, bottom, random (drawn per seed) or cycle (top, middle, bottom in turn by seed)")
    ap.add_argument("--seed", type=int, default=0, help="first episode seed (each attempt uses the next one)")
    ap.add_argument("--resume", action="store_true", help="append to the dataset at --root")
    ap.add_argument("--frames", choices=FRAME_MODES, default="all",
                    help="all: every control step; keyframes: PerAct's replay, the keyframes plus every --every-th "
                         "frame; keyframes-en-route: the same without the replay frames that already hold their "
                         "next keyframe's pose and gripper (a 'stay' action)")
    ap.add_argument("--every", type=int, default=10,
                    help="with --frames keyframes(-en-route): also keep every N-th frame (PerAct's demo augmentation)")
    ap.add_argument("--video", action="store_true", help="store RGB as video (depth stays lossless float32 images)")
    add_push_args(ap)
    return ap.parse_args(argv)


def add_push_args(ap: argparse.ArgumentParser) -> None:
    """--push-to-hub and --private, as the recorder and the importers take them (see `push`)."""
    ap.add_argument("--push-to-hub", action="store_true", help="push with LeRobot's push_to_hub when done")
    ap.add_argument("--private", action="store_true", help="with --push-to-hub: make the Hub repo private")


def check_args(args: argparse.Namespace) -> None:
    if args.condition not in schema.CONDITIONS:
        raise RecordError(f"--condition {args.condition!r} is unknown; expected one of {schema.CONDITIONS}")
    try:
        schema.check_drawer(args.drawer, "--drawer")
    except ValueError as e:
        raise RecordError(str(e)) from None
    if args.episodes < 1:
        raise RecordError(f"--episodes must be at least 1, got {args.episodes}")
    if not 0 <= args.seed < schema.EVAL_SEED_OFFSET:
        raise RecordError(f"--seed must be in [0, {schema.EVAL_SEED_OFFSET}): seeds from {schema.EVAL_SEED_OFFSET} on are evaluation's")
    if args.every < 1:
        raise RecordError(f"--every must be at least 1, got {args.every}")
    args.root = resolve_target(args.repo_id, args.root, args.resume)


def _check_resumable(args: argparse.Namespace) -> None:
    """--resume's checks, after recovery: the dataset is ours, kept the same frames, and its files agree."""
    root: Path = args.root
    if not (root / "meta" / "info.json").is_file():
        raise RecordError(f"--resume: no LeRobot dataset at {root} (meta/info.json is missing)")
    try:
        check_schema(root)
    except SchemaError as e:
        raise RecordError(f"--resume: {e}") from e
    if dataset_metadata(root).get("version") != SCHEMA_VERSION:
        raise RecordError(f"--resume: {root} was recorded with schema v{dataset_metadata(root).get('version')} "
                          f"(readable, but new episodes are v{SCHEMA_VERSION}); record into a new --root")
    problems = dataset_problems(root)
    if problems:
        raise RecordError(
            f"--resume: {root} is inconsistent, so nothing was written:\n  - " + "\n  - ".join(problems)
            + "\nIts files disagree after an interrupted write or a deleted file. Record into a new --root, or "
            "restore the listed files; LeRobot's tools cannot open it either until then.")
    kept = frame_selection(root)
    if kept != (args.frames, args.every if args.frames in KEYFRAME_MODES else None):
        raise RecordError(f"--resume: {root} keeps frames {kept}; pass --frames {kept[0]}"
                          + (f" --every {kept[1]}" if kept[1] else ""))


def kept_frames(demo, frames: str, every: int) -> list[int]:
    """Frame indices to store: all, or PerAct's replay (keyframes.replay_frames), or that replay without the
    frames that have already arrived at their next keyframe (Demo.arrived_frames).

    Evaluation observes the arm at rest at a keyframe; with all frames, ~95% of the rows are mid-motion and the
    settled rows just before a keyframe look like the keyframe itself but target it instead of the next one.
    """
    if frames == "all":
        return list(range(demo.num_frames))
    keep = replay_frames(demo.num_frames, demo.keyframes, every)
    if frames == "keyframes-en-route":
        arrived = demo.arrived_frames()
        keep = [t for t in keep if not arrived[t]]
    return keep


def write_metadata(root: Path, use_videos: bool, frames: str = "all", every: int | None = None) -> None:
    write_dataset_metadata(root, {
        "source": schema.SOURCE_ROBOSUITE, "frames": frames, "every": every if frames in KEYFRAME_MODES else None,
        "workspace_bounds": list(schema.WORKSPACE_BOUNDS), "cameras": list(schema.CAMERAS),
        "conditions": list(schema.CONDITIONS), "drawers": list(schema.DRAWERS), "rgb_video": use_videos,
        "depth_unit": "m", "extrinsics": schema.EXTRINSICS_CONVENTION, "intrinsics": schema.INTRINSICS_CONVENTION})


def demo_frames(demo, keep: list[int] | None = None) -> list[dict]:
    """The dataset rows of one demo's frames `keep` (default all), numpy in the schema's dtypes and shapes.

    `keyframe.next_index` counts in stored rows, so it stays a valid index into the episode when frames are left out.
    """
    keep = list(range(demo.num_frames)) if keep is None else keep
    row_of = {t: i for i, t in enumerate(keep)}
    actions = demo.frame_actions()
    is_kf = np.zeros(demo.num_frames, np.int64)
    is_kf[demo.keyframes] = 1
    nxt = next_keyframe_index(demo.num_frames, demo.keyframes)
    labels = {schema.EPISODE_SEED_KEY: demo.episode.seed,
              schema.EPISODE_CONDITION_KEY: schema.CONDITIONS.index(demo.episode.condition),
              schema.EPISODE_DRAWER_KEY: schema.DRAWERS.index(demo.episode.drawer)}
    rows = []
    for t in keep:
        row = {schema.STATE_KEY: demo.states[t], schema.ACTION_KEY: actions[t],
               schema.IS_KEYFRAME_KEY: np.array([is_kf[t]], np.int64),
               schema.NEXT_KEYFRAME_KEY: np.array([row_of[nxt[t]]], np.int64),
               schema.CONTROLLER_KEY: demo.commands[t].astype(np.float32),
               schema.SIM_TIME_KEY: np.array([t / schema.FPS], np.float32),
               "task": schema.instruction(demo.episode.drawer)}
        for key, value in labels.items():
            row[key] = np.array([value], np.int64)
        for cam, f in demo.frames[t].items():
            row[schema.rgb_key(cam)] = f.rgb
            row[schema.depth_key(cam)] = f.depth
            row[schema.intrinsics_key(cam)] = f.intrinsics.reshape(9)
            row[schema.extrinsics_key(cam)] = f.extrinsics.reshape(16)
        rows.append(row)
    return rows


@contextmanager
def sigint_deferred():
    """Hold SIGINT while an episode is written, then deliver it."""
    pending = []
    previous = signal.getsignal(signal.SIGINT)
    if previous is signal.SIG_IGN:  # started with SIGINT ignored (e.g. `cmd &` in a script): keep it so
        yield
        return
    signal.signal(signal.SIGINT, lambda *_: pending.append(True))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        if pending:
            raise KeyboardInterrupt


def write_episode(args: argparse.Namespace, demo, index: int) -> int:
    """Stage one demo as a finished one-episode dataset (conversion.staging.stage_episode); returns its rows."""
    rows = demo_frames(demo, kept_frames(demo, args.frames, args.every))
    return stage_episode(args.root, args.repo_id, index, rows,
                         features=schema.dataset_features(args.video, args.frames, args.every),
                         fps=schema.FPS, robot_type="panda", use_videos=args.video,
                         write_metadata=lambda work: write_metadata(work, args.video, args.frames, args.every))


def record(args: argparse.Namespace) -> dict:
    check_args(args)
    try:
        with root_lock(args.root), scratch_datasets_cache():
            for line in recover(args.root, args.repo_id):
                print(f"recovered {args.root}: {line}", file=sys.stderr)
            if args.resume:
                _check_resumable(args)
            return _record(args)
    except LockedError as e:  # raised only when taking the lock, before anything is touched
        raise RecordError(str(e)) from None


def _record(args: argparse.Namespace) -> dict:
    from lerobot_peract3d.sim.demo import record_demo
    from lerobot_peract3d.sim.world import CabinetWorld, draw_episode

    start = time.perf_counter()
    done_seeds = recorded_seeds(args.root) if args.resume else []
    seed = max([args.seed - 1, *done_seeds]) + 1
    world = CabinetWorld(draw_episode(seed, args.condition, args.drawer))
    recorded = attempts = failed = frames = 0
    bar = tqdm(total=args.episodes, desc="episodes", unit="ep")
    try:
        while recorded < args.episodes:
            if attempts >= args.episodes * MAX_ATTEMPTS_PER_EPISODE:
                raise RuntimeError(f"the expert failed {failed} of {attempts} attempts; giving up")
            demo = record_demo(world, draw_episode(seed, args.condition, args.drawer), render=True)
            attempts += 1
            seed += 1
            if not demo.success:
                failed += 1
                bar.set_postfix(failed=failed)
                continue
            with sigint_deferred():  # an episode is written whole, and counted, before a SIGINT lands
                frames += write_episode(args, demo, recorded)
                recorded += 1
            bar.update(1)
    except KeyboardInterrupt:
        bar.close()
        with sigint_deferred():
            commit_staged(args.root, args.repo_id)
        print(f"\ninterrupted: {recorded} finished episodes are saved; continue with --resume", file=sys.stderr)
        raise
    finally:
        bar.close()
        world.close()
    with sigint_deferred():
        commit_staged(args.root, args.repo_id)
    seconds = time.perf_counter() - start
    summary = {"episodes": recorded, "attempts": attempts, "failed": failed, "frames": frames,
               "seconds": round(seconds, 1), "root": str(args.root)}
    print(f"recorded {recorded} episodes ({attempts} expert attempts, {failed} failed), {frames} frames, "
          f"{seconds:.1f} s, {frames / max(seconds, 1e-9):.1f} frames/s -> {args.root}")
    if args.push_to_hub:
        push(args.repo_id, args.root, private=args.private)
    return summary


def push(repo_id: str, root: Path, private: bool = False) -> None:
    """Push with LeRobot's own push_to_hub (needs network and a token), with our tags, schema and citation on
    its dataset card, as the dataset's own metadata describes it (recorded or imported)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from conversion.reader import dataset_cameras
    from lerobot_peract3d.cards import dataset_card_kwargs

    meta = {**dataset_metadata(root), "image_sizes": dataset_cameras(root)}
    LeRobotDataset(repo_id, root=root).push_to_hub(private=private, **dataset_card_kwargs(meta))


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        record(args)
    except TargetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
