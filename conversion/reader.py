"""Reading peract3d datasets: the schema marker, its check, and one function that opens a dataset right.

    from conversion.reader import open_dataset
    ds = open_dataset("local/open_drawer", root="data/open_drawer")  # local folder
    ds = open_dataset("local/open_drawer")  # $HF_LEROBOT_HOME/local/open_drawer, works with HF_HUB_OFFLINE=1
    ds = open_dataset("user/open_drawer")  # pulled from the Hub by LeRobot's own client when online

`LeRobotDataset(repo_id, root=..., depth_output_unit="m")` reads the same data; `open_dataset` adds the schema
check and makes metres the depth unit, which the policy requires.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from lerobot_peract3d import schema

METADATA_FILE = "meta/peract3d.json"  # our schema's name, version, workspace bounds, condition names
SCHEMA_NAME = "peract3d-drawer"
SCHEMA_VERSION = 1


class SchemaError(ValueError):
    """A dataset that is not of this schema; the message names the file, feature or shape at fault."""


def check_schema(root: Path) -> None:
    """Raise SchemaError unless `root` holds a dataset of this schema (its features and shapes included)."""
    meta_path = root / METADATA_FILE
    if not meta_path.is_file():
        raise SchemaError(f"{root} is not a peract3d dataset ({METADATA_FILE} is missing)")
    meta = json.loads(meta_path.read_text())
    if meta.get("schema") != SCHEMA_NAME or meta.get("version") != SCHEMA_VERSION:
        raise SchemaError(f"{root} has schema {meta.get('schema')!r} v{meta.get('version')}, "
                          f"this code reads and writes {SCHEMA_NAME!r} v{SCHEMA_VERSION}")
    info = json.loads((root / "meta" / "info.json").read_text())
    expected = schema.dataset_features(use_videos=meta.get("rgb_video", False))
    missing = sorted(set(expected) - set(info.get("features", {})))
    if missing:
        raise SchemaError(f"{root} lacks features {missing}")
    for key, ft in expected.items():
        if list(info["features"][key]["shape"]) != list(ft["shape"]):
            raise SchemaError(f"feature {key!r} has shape {info['features'][key]['shape']} in {root}, "
                              f"expected {list(ft['shape'])}")


def recorded_seeds(root: Path) -> list[int]:
    """Seeds of the episodes already in a dataset (read from its parquet data, no LeRobot needed)."""
    import pyarrow.parquet as pq

    seeds: set[int] = set()
    for f in sorted((root / "data").glob("chunk-*/file-*.parquet")):
        col = pq.read_table(f, columns=["episode.seed"]).column("episode.seed").to_pylist()
        seeds.update(int(np.asarray(v).reshape(-1)[0]) for v in col)
    return sorted(seeds)


def open_dataset(repo_id: str, root: str | Path | None = None, **kwargs):
    """A LeRobotDataset of this schema with depth in metres (LeRobot's default unit is millimetres)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(repo_id, root=root, depth_output_unit="m", **kwargs)
    check_schema(Path(ds.root))
    return ds
