"""The recorder's write path: episodes are staged beside the dataset and committed into it by rename.

Layout beside `root`: `.<name>.staging/` holds `tmp-N` (an episode being written), `episode-N` (a finished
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
from contextlib import contextmanager
from pathlib import Path

from lerobot_peract3d import schema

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
