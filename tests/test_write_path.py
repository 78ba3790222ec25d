"""The shared write path (conversion/staging.py: lock, staged episodes, journaled merge and swap) under SIGKILL at
every stage, and LeRobot's file packing, driven through the RLBench importer: its synthetic episodes cost no
simulation, so each stage runs in seconds. The recorder writes through the same functions; test_record.py kills
the recorder itself mid-episode (SIGINT and SIGKILL) and resumes it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conversion import rlbench
from conversion.dataset_format import dataset_problems
from conversion.reader import open_dataset
from conversion.write_path import KILL_AT_ENV, staging_dir
from lerobot_peract3d import schema
from rlbench_episode import CAMERAS, write_episode

REPO = "local/write_path_test"
# (stage, episodes in the dataset once recovered): a finished episode is never lost, a partial one is dropped
KILL_STAGES = [("episode_written", 2), ("episode_staged", 3), ("merged", 3), ("journal", 3), ("old_root_aside", 3),
               ("merged_in", 3)]


def synthetic_episodes(folder: Path, count: int) -> Path:
    src = folder / "all_variations" / "episodes"
    for i in range(count):
        write_episode(src / f"episode{i}", variation=i % 3, box=(0.15 + 0.02 * i, 0.0, 0.9))
    return src


def import_args(src: Path, root: Path, *extra: str) -> list[str]:
    return ["--src", str(src), "--repo-id", REPO, "--root", str(root), "--cameras", *CAMERAS, *extra]


def source_indices(root: Path) -> list[int]:
    ds = open_dataset(REPO, root)
    return sorted(set(np.stack(ds.hf_dataset.with_format("numpy")[schema.EPISODE_SOURCE_INDEX_KEY]).ravel().tolist()))


@pytest.mark.slow
@pytest.mark.parametrize("stage,episodes", KILL_STAGES)
def test_kill_at_every_stage_of_the_write_loses_no_finished_episode(tmp_path, stage, episodes):
    """SIGKILL the writer at each fault point: root is always a consistent committed dataset (or absent mid-swap);
    the reader recovers it with every finished episode, and --resume adds only what is missing. Episodes 0 and
    1 are in the dataset before; the killed run adds episode 2."""
    src = synthetic_episodes(tmp_path / "src", 3)
    root = tmp_path / "ds"
    assert rlbench.main(import_args(src, root, "--episodes", "0", "1")) == 0
    env = {**os.environ, KILL_AT_ENV: stage, "HF_HUB_OFFLINE": "1"}
    r = subprocess.run([sys.executable, "-m", "conversion.rlbench", *import_args(src, root, "--resume")], env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == -signal.SIGKILL, r.stderr[-2000:]
    if root.exists():
        assert dataset_problems(root) == []  # never a half-written root
    else:
        assert stage == "old_root_aside"
    ds = open_dataset(REPO, root)
    assert ds.meta.total_episodes == episodes and not staging_dir(root).exists()
    _ = ds[ds.num_frames - 1]
    assert rlbench.main(import_args(src, root, "--resume")) == 0
    assert source_indices(root) == [0, 1, 2]  # nothing lost, nothing written twice
    assert open_dataset(REPO, root).meta.total_episodes == 3 and dataset_problems(root) == []


@pytest.mark.slow
def test_ten_episodes_pack_into_lerobots_files(tmp_path):
    """10 episodes -> as many files as LeRobot's own writer makes for them in one go (one data file and one
    episodes file below 100 MB), not one pair per episode; and no Arrow copy of the episodes and merges is left in
    HF datasets' cache (the writer's loads use a scratch cache)."""
    import datasets

    cache = Path(datasets.config.HF_DATASETS_CACHE)
    root = tmp_path / "ds"
    assert rlbench.main(import_args(synthetic_episodes(tmp_path / "src", 10), root)) == 0
    assert Path(datasets.config.HF_DATASETS_CACHE) == cache and not list(cache.rglob("*.arrow"))
    assert len(list((root / "data").rglob("*.parquet"))) == 1
    assert len(list((root / "meta" / "episodes").rglob("*.parquet"))) == 1
    assert source_indices(root) == list(range(10))
