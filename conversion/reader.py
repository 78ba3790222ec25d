"""Opening a peract3d dataset right: an interrupted write recovered first, the files cross-checked, the schema
checked, depth in metres.

    from conversion.reader import open_dataset
    ds = open_dataset("local/open_drawer", root="data/open_drawer")  # local folder
    ds = open_dataset("local/open_drawer")  # $HF_LEROBOT_HOME/local/open_drawer, works with HF_HUB_OFFLINE=1
    ds = open_dataset("user/open_drawer")  # pulled from the Hub by LeRobot's own client when online

`LeRobotDataset(repo_id, root=..., depth_output_unit="m")` reads the same data; `open_dataset` adds the checks
and makes metres the depth unit, which the policy requires.
"""

from __future__ import annotations

import sys
from pathlib import Path

from conversion.dataset_format import DatasetError, check_schema, dataset_problems
from conversion.write_path import recover_if_idle


def open_dataset(repo_id: str, root: str | Path | None = None, **kwargs):
    """A LeRobotDataset of this schema with depth in metres (LeRobot's default unit is millimetres)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if root is not None:
        for line in recover_if_idle(Path(root), repo_id):  # a recorder killed mid-commit, or with staged episodes
            print(f"recovered {root}: {line}", file=sys.stderr)
    if root is not None and (Path(root) / "meta" / "info.json").is_file():
        problems = dataset_problems(Path(root))
        if problems:
            raise DatasetError(f"{root} is inconsistent:\n  - " + "\n  - ".join(problems))
    ds = LeRobotDataset(repo_id, root=root, depth_output_unit="m", **kwargs)
    check_schema(Path(ds.root))
    return ds
