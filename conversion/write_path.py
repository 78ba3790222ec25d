"""The one write path of every dataset source (the recorder's worlds, the RLBench importer): which frames an
episode stores and their rows, the dataset's metadata, and the kill-safe staging, locking, recovery and resume.

    with DatasetWriter(spec, resume=args.resume) as writer:   # lock, recover, check --resume
        for episode in ...:
            writer.write(episode_rows(...))                   # staged whole, SIGINT held meanwhile
    # committed into root on leaving, whatever ended the loop

Episodes are staged beside the dataset and committed into it by rename. Layout beside `root`: `.<name>.staging/` holds `tmp-N` (an episode being written), `episode-N` (a finished
episode, a one-episode LeRobot dataset), `merged` (root plus the staged episodes, packed by LeRobot's own
aggregate_datasets), `commit.json` (the journal: which episodes `merged` holds) and `previous` (the old root
during the swap). `.<name>.lock` is the writers' lock. At every instant `root` is a complete, committed dataset
or, for the instant between the swap's two renames, absent with the journal saying how to finish; `recover`
brings any interrupted state to a committed one without losing a finished episode.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import signal
import sys
import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from conversion.dataset_format import (
    SchemaError, check_schema, dataset_cameras, dataset_metadata, dataset_problems, write_dataset_metadata,
)
from lerobot_peract3d import schema
from lerobot_peract3d.keyframes import next_keyframe_index, replay_frames

KILL_AT_ENV = "PERACT3D_RECORD_KILL_AT"  # fault injection for the write-path tests (see fault_point)
COMMIT_JOURNAL = "commit.json"


@contextmanager
def scratch_datasets_cache():
    """Keeps the Arrow copies of this process's dataset loads in a temporary folder, removed on exit. Writing an
    episode, and each merge of the staged episodes into the root (LeRobot's aggregate reads the whole growing
    destination), makes one in HF datasets' cache that is never read again: 1.6 GB in ~/.cache for 40 recorded
    episodes, measured."""
    import tempfile

    import datasets

    previous = datasets.config.HF_DATASETS_CACHE
    with tempfile.TemporaryDirectory(prefix="peract3d-record-datasets-cache-") as scratch:
        datasets.config.HF_DATASETS_CACHE = Path(scratch)
        try:
            yield
        finally:
            datasets.config.HF_DATASETS_CACHE = previous


class TargetError(ValueError):
    """A --repo-id / --root that cannot be written as asked: the message says why and what to do."""


def resolve_target(repo_id: str, root: Path | None, resume: bool) -> Path:
    """The dataset folder a writer will fill, checked before any work: a Hub-style repo id, a root that is new
    (or, with `resume`, a dataset or its staged episodes), no interrupted run left behind, a writable parent.
    Without `root`: $HF_LEROBOT_HOME/<repo_id>."""
    from huggingface_hub.utils import HFValidationError, validate_repo_id

    try:
        validate_repo_id(repo_id)
    except HFValidationError as e:
        raise TargetError(f"--repo-id {repo_id!r} is not a Hub-style repo id (namespace/name of letters, digits, "
                          f"'-', '_', '.'): {e}") from None
    if root is None:
        from lerobot.utils.constants import HF_LEROBOT_HOME

        root = HF_LEROBOT_HOME / repo_id
    root = Path(root)
    if root.exists() and not root.is_dir():
        raise TargetError(f"--root {root} is a file, not a dataset folder")
    if resume:
        if not (root / "meta" / "info.json").is_file() and not staging_dir(root).is_dir():
            raise TargetError(f"--resume: no LeRobot dataset at {root} (meta/info.json is missing)")
    elif root.exists():
        raise TargetError(f"--root {root} already exists; pass --resume to append to it (nothing was overwritten)")
    elif staging_dir(root).is_dir():
        raise TargetError(f"an interrupted run left finished episodes in {staging_dir(root)}: pass --resume to keep "
                          f"them, or delete that folder to start over")
    _check_writable(_existing_parent(root.absolute().parent))
    return root


def _existing_parent(path: Path) -> Path:
    while not path.exists():
        path = path.parent
    return path


def _check_writable(folder: Path) -> None:
    """Fail before any work, not after: a read-only --root would otherwise cost a whole episode first."""
    import tempfile

    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as e:
        raise TargetError(f"cannot write in {folder} ({e.strerror}): choose another --root") from None


class LockedError(RuntimeError):
    """Another writer holds the dataset's lock."""


@contextmanager
def root_lock(root: Path):
    """An exclusive lock on the dataset root for the whole run (a lock file beside it, since a new root does not
    exist yet): a second recorder on the same root stops at once instead of corrupting the first one's files."""
    lock_path = root.absolute().parent / f".{root.name}.lock"
    lock_path.parent.mkdir(parents=True, exist_ok=True)
    with open(lock_path, "a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise LockedError(f"another recorder is writing {root} (it holds {lock_path}); wait for it to finish")
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def staging_dir(root: Path) -> Path:
    """Where episodes wait to be committed into `root`: beside it, so that renames stay on one filesystem."""
    root = Path(root).absolute()
    return root.parent / f".{root.name}.staging"


def fault_point(stage: str) -> None:
    """Fault injection for the write-path tests: PERACT3D_RECORD_KILL_AT=<stage> SIGKILLs this process there."""
    if os.environ.get(KILL_AT_ENV) == stage:
        os.kill(os.getpid(), signal.SIGKILL)


def stage_episode(root: Path, repo_id: str, index: int, rows: list[dict], *, features: dict, fps: int,
                  robot_type: str, use_videos: bool, write_metadata) -> int:
    """Write one episode's rows as a one-episode LeRobot dataset in the staging folder and commit it there by
    rename; returns the rows stored. A kill leaves either nothing or a `tmp-*` folder that the next run discards.
    `write_metadata(folder)` adds our meta/peract3d.json to the episode before it is committed."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    stage = staging_dir(root)
    work, done = stage / f"tmp-{index:06d}", stage / f"episode-{index:06d}"
    shutil.rmtree(work, ignore_errors=True)
    stage.mkdir(parents=True, exist_ok=True)
    try:
        ds = LeRobotDataset.create(repo_id, fps=fps, features=features, root=work, robot_type=robot_type,
                                   use_videos=use_videos, image_writer_threads=4)
        for row in rows:
            ds.add_frame(row)
        ds.save_episode()
        ds.finalize()
        write_metadata(work)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        _remove_if_empty(stage)
        raise
    fault_point("episode_written")
    os.replace(work, done)
    fault_point("episode_staged")
    return len(rows)


def commit_staged(root: Path, repo_id: str) -> int:
    """Merge `root` (when it exists) and every staged episode into one dataset with LeRobot's own file packing
    (aggregate_datasets), then swap it in by rename. Returns the episodes committed.

    Every instant is recoverable (`recover`): before the journal is written the old root is untouched; after
    it, the merged copy is complete and the swap is two renames, finished by whoever comes next.
    """
    from lerobot.datasets.aggregate import aggregate_datasets

    stage = staging_dir(root)
    staged = sorted(stage.glob("episode-*"))
    if not staged:
        return 0
    merged = stage / "merged"
    shutil.rmtree(merged, ignore_errors=True)
    sources = ([root] if (root / "meta" / "info.json").is_file() else []) + staged
    aggregate_datasets(repo_ids=[repo_id] * len(sources), aggr_repo_id=repo_id, roots=sources, aggr_root=merged)
    shutil.copy2(staged[0] / schema.METADATA_FILE, merged / schema.METADATA_FILE)
    fault_point("merged")
    journal = stage / COMMIT_JOURNAL
    tmp = journal.with_suffix(".tmp")
    tmp.write_text(json.dumps({"episodes": [d.name for d in staged]}))
    os.replace(tmp, journal)
    fault_point("journal")
    _finish_commit(root)
    return len(staged)


def _finish_commit(root: Path) -> None:
    """The journal's commit from wherever it stopped: old root aside, merged copy in, clean up."""
    stage = staging_dir(root)
    journal, merged, previous = stage / COMMIT_JOURNAL, stage / "merged", stage / "previous"
    if merged.is_dir():
        if root.exists() and not previous.exists():
            os.replace(root, previous)
            fault_point("old_root_aside")
        os.replace(merged, root)
        fault_point("merged_in")
    for name in json.loads(journal.read_text())["episodes"]:
        shutil.rmtree(stage / name, ignore_errors=True)
    shutil.rmtree(previous, ignore_errors=True)
    journal.unlink()
    _remove_if_empty(stage)


def _remove_if_empty(folder: Path) -> None:
    if folder.is_dir() and not any(folder.iterdir()):
        folder.rmdir()


def recover_if_idle(root: Path, repo_id: str) -> list[str]:
    """`recover`, unless a recorder is writing (it holds the lock): then `root` stays as last committed."""
    if not staging_dir(root).is_dir():
        return []
    try:
        with root_lock(Path(root)):
            return recover(Path(root), repo_id)
    except LockedError:
        return []


def recover(root: Path, repo_id: str) -> list[str]:
    """Bring `root` to a committed state after an interrupted run: finish a journaled commit, drop a partly
    written episode or merge, and commit the episodes that were staged. Returns what was done, for the user."""
    stage = staging_dir(root)
    if not stage.is_dir():
        return []
    done = []
    if (stage / COMMIT_JOURNAL).is_file():
        _finish_commit(root)
        done.append("finished an interrupted commit")
    for partial in sorted(stage.glob("tmp-*")) + ([stage / "merged"] if (stage / "merged").exists() else []):
        shutil.rmtree(partial, ignore_errors=True)
        done.append(f"dropped {partial.name} (an episode or merge cut off mid-write)")
    n = commit_staged(root, repo_id) if stage.is_dir() else 0
    if n:
        done.append(f"committed {n} finished episode(s) that were staged")
    _remove_if_empty(stage)
    return done


# ---------------------------------------------------------------- which frames an episode stores, and their rows
FRAME_MODES = ("all", "keyframes", "keyframes-en-route")
KEYFRAME_MODES = FRAME_MODES[1:]  # the modes that keep every --every-th frame


@dataclass(frozen=True)
class KeptFrames:
    """The frames of one episode that are stored, in order, with what their rows say about keyframes.

    `next_row` counts stored rows within the episode, so it stays a valid index when frames are left out."""

    frames: list[int]  # source frame indices
    next_frame: list[int]  # each one's next keyframe (PerAct: the first keyframe strictly after it)
    next_row: list[int]  # that keyframe's row among the stored ones
    is_keyframe: list[bool]

    @classmethod
    def select(cls, num_frames: int, keyframes: list[int], mode: str, every: int,
               arrived: np.ndarray | None = None) -> "KeptFrames":
        """all: every frame; keyframes: PerAct's replay (keyframes.replay_frames); keyframes-en-route: that replay
        without the frames that already hold their next keyframe's pose and gripper (`arrived`, (T,) bool)."""
        if mode not in FRAME_MODES:
            raise ValueError(f"frames mode {mode!r} is unknown; expected one of {FRAME_MODES}")
        keep = list(range(num_frames)) if mode == "all" else replay_frames(num_frames, keyframes, every)
        if mode == "keyframes-en-route":
            if arrived is None:
                raise ValueError("frames mode 'keyframes-en-route' needs the frames that have arrived")
            keep = [t for t in keep if not arrived[t]]
        nxt = next_keyframe_index(num_frames, keyframes)
        row_of = {t: i for i, t in enumerate(keep)}
        kf = set(keyframes)
        return cls(frames=keep, next_frame=[int(nxt[t]) for t in keep],
                   next_row=[row_of[int(nxt[t])] for t in keep], is_keyframe=[t in kf for t in keep])


def camera_columns(cam: str, rgb: np.ndarray, depth: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray
                   ) -> dict[str, np.ndarray]:
    """One camera's columns of a row: RGB (H, W, 3) uint8, depth (H, W, 1) float32 metres, K and camera-to-world
    flattened (schema.camera_features)."""
    return {schema.rgb_key(cam): rgb, schema.depth_key(cam): depth,
            schema.intrinsics_key(cam): np.asarray(intrinsics, np.float32).reshape(9),
            schema.extrinsics_key(cam): np.asarray(extrinsics, np.float32).reshape(16)}


def episode_rows(kept: KeptFrames, task: str, frame_columns: Callable[[int], dict], labels: dict[str, int],
                 on_row: Callable[[], None] | None = None) -> list[dict]:
    """The dataset rows of one episode's kept frames: `frame_columns(t)` gives frame t's state, action, cameras and
    any other per-frame columns; the keyframe bookkeeping, the episode's labels and the task are added here."""
    rows = unlabeled_rows(kept.frames, task, frame_columns, labels, on_row)
    for row, next_row, is_kf in zip(rows, kept.next_row, kept.is_keyframe):
        row[schema.IS_KEYFRAME_KEY] = np.array([int(is_kf)], np.int64)
        row[schema.NEXT_KEYFRAME_KEY] = np.array([next_row], np.int64)
    return rows


def unlabeled_rows(frames: list[int], task: str, frame_columns: Callable[[int], dict], labels: dict[str, int],
                   on_row: Callable[[], None] | None = None) -> list[dict]:
    """The rows of `frames` with the episode's labels and task added (an unlabeled dataset's whole rows)."""
    rows = []
    for t in frames:
        row = {**frame_columns(t), "task": task}
        for key, value in labels.items():
            row[key] = np.array([value], np.int64)
        rows.append(row)
        if on_row is not None:
            on_row()
    return rows


# ---------------------------------------------------------------- the dataset a writer fills
@dataclass
class DatasetSpec:
    """What every episode of one dataset shares: LeRobot's features and settings, and our metadata
    (meta/peract3d.json: source, frame selection, cameras, bounds, ...)."""

    repo_id: str
    root: Path
    features: dict
    fps: int
    robot_type: str
    use_videos: bool
    metadata: dict = field(default_factory=dict)
    # metadata fields a --resume must find equal in the dataset, each with the flag that sets it
    resume_must_match: dict[str, str] = field(default_factory=dict)


def dataset_metadata_for(source: str, frames: str, every: int | None, cameras, scene_bounds, rgb_video: bool,
                         **extra) -> dict:
    """meta/peract3d.json's facts, as every source writes them."""
    return {"source": source, "frames": frames, "every": every if frames in KEYFRAME_MODES else None,
            "workspace_bounds": [float(x) for x in scene_bounds], "cameras": list(cameras), "rgb_video": rgb_video,
            "depth_unit": "m", "extrinsics": schema.EXTRINSICS_CONVENTION, "intrinsics": schema.INTRINSICS_CONVENTION,
            **extra}


class ResumeError(TargetError):
    """--resume into a dataset that cannot take the new episodes; the message says why and what to pass."""


def check_resumable(spec: DatasetSpec) -> None:
    """--resume's checks, after recovery: the dataset is of this schema and version, its files agree, and it was
    written with the same source, frames, cameras and bounds as the new episodes (else: the flags to pass)."""
    root = spec.root
    if not (root / "meta" / "info.json").is_file():
        raise ResumeError(f"--resume: no LeRobot dataset at {root} (meta/info.json is missing)")
    try:
        check_schema(root)
    except SchemaError as e:
        raise ResumeError(f"--resume: {e}") from e
    held = dataset_metadata(root)
    if held.get("source") != spec.metadata["source"] or held.get("version") != schema.SCHEMA_VERSION:
        raise ResumeError(f"--resume: {root} is a {held.get('source')!r} dataset of schema v{held.get('version')}, "
                          f"not {spec.metadata['source']!r} v{schema.SCHEMA_VERSION}: write into a new --root")
    problems = dataset_problems(root)
    if problems:
        raise ResumeError(
            f"--resume: {root} is inconsistent, so nothing was written:\n  - " + "\n  - ".join(problems)
            + "\nIts files disagree after an interrupted write or a deleted file. Write into a new --root, or "
            "restore the listed files; LeRobot's tools cannot open it either until then.")
    held_frames = (held.get("frames", "all"), held.get("every"))
    if held_frames != (spec.metadata["frames"], spec.metadata["every"]):
        raise ResumeError(f"--resume: {root} keeps frames {held_frames}; pass --frames {held_frames[0]}"
                          + (f" --every {held_frames[1]}" if held_frames[1] else ""))
    for key, flag in spec.resume_must_match.items():
        if _as_plain(held.get(key)) != _as_plain(spec.metadata.get(key)):
            raise ResumeError(f"--resume: {root} holds {key} {held.get(key)}; pass {flag} with them")


def _as_plain(value):
    return [float(x) if isinstance(x, (int, float)) else x for x in value] if isinstance(value, list) else value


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


class DatasetWriter:
    """Writes episodes into `spec.root` by the kill-safe path above, for the whole run of one source: holds the
    root's lock, recovers an interrupted run, checks --resume, stages each episode whole and commits them all on
    leaving (SIGINT included: the finished episodes are committed, then it propagates)."""

    def __init__(self, spec: DatasetSpec, resume: bool):
        self.spec, self.resume = spec, resume
        self.episodes = self.frames = 0
        self.seconds = {"setup": 0.0, "write": 0.0, "merge": 0.0}
        self._stack = None

    def __enter__(self) -> "DatasetWriter":
        from contextlib import ExitStack

        start = time.perf_counter()
        import lerobot.datasets.lerobot_dataset  # noqa: F401  (its import, ~6 s on one core, is the setup's time)

        stack = ExitStack()
        try:
            stack.enter_context(root_lock(self.spec.root))
        except LockedError as e:  # raised only when taking the lock, before anything is touched
            raise TargetError(str(e)) from None
        try:
            stack.enter_context(scratch_datasets_cache())
            for line in recover(self.spec.root, self.spec.repo_id):
                print(f"recovered {self.spec.root}: {line}", file=sys.stderr)
            if self.resume:
                check_resumable(self.spec)
        except BaseException:
            stack.close()
            raise
        self._stack = stack
        self.seconds["setup"] = time.perf_counter() - start
        return self

    def write(self, rows: list[dict]) -> int:
        """Stage one episode's rows (SIGINT held until it is staged); returns the rows stored."""
        start = time.perf_counter()
        spec = self.spec
        with sigint_deferred():
            n = stage_episode(spec.root, spec.repo_id, self.episodes, rows, features=spec.features, fps=spec.fps,
                              robot_type=spec.robot_type, use_videos=spec.use_videos,
                              write_metadata=lambda work: write_dataset_metadata(work, spec.metadata))
            self.episodes += 1
            self.frames += n
        self.seconds["write"] += time.perf_counter() - start
        return n

    def __exit__(self, *exc) -> None:
        start = time.perf_counter()
        try:
            with sigint_deferred():
                commit_staged(self.spec.root, self.spec.repo_id)
        finally:
            self.seconds["merge"] = time.perf_counter() - start
            self._stack.close()


def add_push_args(ap) -> None:
    """--push-to-hub and --private, as every writer's CLI takes them (see `push`)."""
    ap.add_argument("--push-to-hub", action="store_true", help="push with LeRobot's push_to_hub when done")
    ap.add_argument("--private", action="store_true", help="with --push-to-hub: make the Hub repo private")


def push(repo_id: str, root: Path, private: bool = False) -> None:
    """Push with LeRobot's own push_to_hub (needs network and a token), with our tags, schema and citation on
    its dataset card, as the dataset's own metadata describes it (recorded or imported)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_peract3d.cards import dataset_card_kwargs

    meta = {**dataset_metadata(root), "image_sizes": dataset_cameras(root)}
    LeRobotDataset(repo_id, root=root).push_to_hub(private=private, **dataset_card_kwargs(meta))
