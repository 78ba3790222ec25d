"""What a peract3d dataset is on disk, read from its files alone (no LeRobot): our metadata file, the schema check,
the cross-check of LeRobot's files after an interrupted write, and the per-frame labels.

The write path (conversion/write_path.py) and the reader (conversion/reader.py) both stand on this module.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from lerobot_peract3d import schema

METADATA_FILE, SCHEMA_NAME, SCHEMA_VERSION = schema.METADATA_FILE, schema.SCHEMA_NAME, schema.SCHEMA_VERSION


class SchemaError(ValueError):
    """A dataset that is not of this schema; the message names the file, feature or shape at fault."""


def dataset_metadata(root: Path) -> dict:
    """Our dataset-level facts: meta/peract3d.json, or for a dataset that LeRobot's tools rewrote (which drop
    that file), the same facts from the features' `info` (schema marker, source, bounds, frame selection)."""
    root = Path(root)
    path = root / METADATA_FILE
    if path.is_file():
        meta = json.loads(path.read_text())
        meta.setdefault("source", schema.SOURCE_ROBOSUITE)  # datasets from before v3 are all the recorder's
        return meta
    features = json.loads((root / "meta" / "info.json").read_text()).get("features", {})
    cameras = schema.rgbd_cameras(features)
    marker = features.get(schema.intrinsics_key(cameras[0]), {}).get("info") or {} if cameras else {}
    if "schema" not in marker:
        raise SchemaError(f"{root} is not a peract3d dataset ({METADATA_FILE} is missing and its features carry "
                          f"no peract3d schema marker)")
    selection = (features.get(schema.IS_KEYFRAME_KEY, {}).get("info") or {} if schema.is_labeled(features)
                 else {"frames": schema.UNLABELED_FRAMES})
    where = schema.bounds_info(features)
    return {"schema": marker["schema"], "version": marker.get("schema_version"),
            "source": where.get("source", schema.SOURCE_ROBOSUITE),
            "frames": selection.get("frames", "all"), "every": selection.get("every"),
            "workspace_bounds": where.get(schema.SCENE_BOUNDS_INFO, list(schema.WORKSPACE_BOUNDS)),
            "cameras": cameras, "rgb_video": features.get(schema.rgb_key(cameras[0]), {}).get("dtype") == "video"}


def write_dataset_metadata(root: Path, meta: dict) -> None:
    """meta/peract3d.json, written whole or not at all."""
    tmp = Path(root) / (METADATA_FILE + ".tmp")
    tmp.write_text(json.dumps({"schema": SCHEMA_NAME, "version": SCHEMA_VERSION, **meta}, indent=2))
    tmp.replace(Path(root) / METADATA_FILE)


def dataset_cameras(root: Path) -> dict[str, tuple[int, int]]:
    """Camera name -> (height, width) of a peract3d dataset, in its declared order."""
    root = Path(root)
    features = json.loads((root / "meta" / "info.json").read_text()).get("features", {})
    cams = {}
    for cam in dataset_metadata(root).get("cameras", []):
        ft = features.get(schema.rgb_key(cam))
        if ft is None:
            raise SchemaError(f"{root} declares camera {cam!r} but has no feature {schema.rgb_key(cam)!r}")
        cams[cam] = (int(ft["shape"][0]), int(ft["shape"][1]))
    return cams


def check_schema(root: Path) -> None:
    """Raise SchemaError unless `root` holds a dataset of this schema (its features and shapes included)."""
    root = Path(root)
    meta = dataset_metadata(root)
    version = meta.get("version")
    if meta.get("schema") != SCHEMA_NAME or version not in schema.READABLE_SCHEMA_VERSIONS:
        raise SchemaError(f"{root} has schema {meta.get('schema')!r} v{version}, this code reads "
                          f"{SCHEMA_NAME!r} v{schema.READABLE_SCHEMA_VERSIONS} and writes v{SCHEMA_VERSION}")
    if meta["source"] not in schema.SOURCES:
        raise SchemaError(f"{root} has source {meta['source']!r}; expected one of {schema.SOURCES}")
    info = json.loads((root / "meta" / "info.json").read_text())
    frames = schema.UNLABELED_FRAMES if meta.get("frames") == schema.UNLABELED_FRAMES else "all"
    expected = {k: ft for k, ft in schema.dataset_features(use_videos=meta.get("rgb_video", False), frames=frames,
                                                           cameras=dataset_cameras(root), source=meta["source"]).items()
                if schema.FEATURES_SINCE.get(k, 0) <= version}
    missing = sorted(set(expected) - set(info.get("features", {})))
    if missing:
        raise SchemaError(f"{root} lacks features {missing}")
    for key, ft in expected.items():
        if list(info["features"][key]["shape"]) != list(ft["shape"]):
            raise SchemaError(f"feature {key!r} has shape {info['features'][key]['shape']} in {root}, "
                              f"expected {list(ft['shape'])}")


class DatasetError(ValueError):
    """A dataset whose files disagree with each other (an interrupted write, a deleted or truncated file)."""


def dataset_problems(root: Path) -> list[str]:
    """Cross-check a local LeRobot v3 dataset's files without loading it: meta/info.json against meta/episodes,
    the data files (readable, rows = total_frames, each episode's rows in its file) and the videos (present,
    readable, long enough). Returns one line per problem; [] means consistent."""
    import pyarrow.parquet as pq

    root = Path(root)
    info_path = root / "meta" / "info.json"
    try:
        info = json.loads(info_path.read_text())
    except (OSError, ValueError) as e:
        return [f"{info_path} is unreadable ({e})"]
    problems: list[str] = []
    episodes: list[dict] = []
    for f in sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet")):
        try:
            t = pq.read_table(f)
        except Exception as e:  # noqa: BLE001 (pyarrow raises several types for a truncated file)
            problems.append(f"{f.relative_to(root)} is unreadable ({type(e).__name__}: {e})")
            continue
        episodes += t.select([c for c in t.column_names if not c.startswith("stats/")]).to_pylist()
    n_ep = info.get("total_episodes", 0)
    if len(episodes) != n_ep:
        problems.append(f"meta/info.json counts {n_ep} episodes but meta/episodes holds {len(episodes)}")
    rows: dict[str, int] = {}
    for f in sorted((root / "data").glob("chunk-*/file-*.parquet")):
        rel = str(f.relative_to(root))
        try:
            rows[rel] = pq.read_metadata(f).num_rows
        except Exception as e:  # noqa: BLE001
            problems.append(f"{rel} is unreadable ({type(e).__name__}: {e})")
    if not any("data/" in p and "unreadable" in p for p in problems) and sum(rows.values()) != info.get("total_frames"):
        problems.append(f"meta/info.json counts {info.get('total_frames')} frames but the data files hold "
                        f"{sum(rows.values())}")
    used: set[str] = set()
    for ep in sorted(episodes, key=lambda e: e["episode_index"]):
        rel = info["data_path"].format(chunk_index=ep["data/chunk_index"], file_index=ep["data/file_index"])
        used.add(rel)
        if not (root / rel).is_file():
            problems.append(f"episode {ep['episode_index']}'s data file {rel} is missing")
        if ep["dataset_to_index"] - ep["dataset_from_index"] != ep["length"]:
            problems.append(f"episode {ep['episode_index']}'s row range does not match its length")
        for key in [k for k, ft in info.get("features", {}).items() if ft.get("dtype") == "video"]:
            video = root / info["video_path"].format(video_key=key, chunk_index=ep[f"videos/{key}/chunk_index"],
                                                     file_index=ep[f"videos/{key}/file_index"])
            problem = _video_problem(video, float(ep[f"videos/{key}/to_timestamp"]))
            if problem:
                problems.append(f"episode {ep['episode_index']}'s video {video.relative_to(root)} {problem}")
    for rel in sorted(set(rows) - used):
        problems.append(f"{rel} holds {rows[rel]} rows of no episode in meta/episodes (an interrupted write)")
    return problems


def _video_problem(path: Path, needed_s: float) -> str | None:
    import av

    if not path.is_file() or path.stat().st_size == 0:
        return "is missing or empty"
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            seconds = float(stream.duration * stream.time_base) if stream.duration else float(container.duration or 0) / 1e6
    except Exception as e:  # noqa: BLE001
        return f"is unreadable ({type(e).__name__})"
    if seconds + 0.1 < needed_s:
        return f"is {seconds:.2f} s long, shorter than the {needed_s:.2f} s its episodes need (truncated)"
    return None


def frame_selection(root: Path) -> tuple[str, int | None]:
    """(frames mode, every) a dataset was recorded with (datasets from before the option kept all frames)."""
    meta = dataset_metadata(root)
    return meta.get("frames", "all"), meta.get("every")


def episode_labels(root: Path, keys: list[str]) -> list[dict[str, int]]:
    """The distinct values of per-frame integer labels (e.g. schema.EPISODE_LABEL_KEYS) over a dataset's frames,
    read from its parquet data (no LeRobot needed), in order of first appearance."""
    import pyarrow.parquet as pq

    seen: dict[tuple, None] = {}
    for f in sorted((Path(root) / "data").glob("chunk-*/file-*.parquet")):
        table = pq.read_table(f, columns=keys).to_pydict()
        for values in zip(*(table[k] for k in keys)):
            seen.setdefault(tuple(int(np.asarray(v).reshape(-1)[0]) for v in values), None)
    return [dict(zip(keys, values)) for values in seen]


def recorded_drawers(root: Path) -> dict[int, str]:
    """Seed -> target drawer of the drawer world's episodes already in a dataset."""
    rows = episode_labels(root, [schema.EPISODE_SEED_KEY, schema.EPISODE_DRAWER_KEY])
    return dict(sorted((r[schema.EPISODE_SEED_KEY], schema.DRAWERS[r[schema.EPISODE_DRAWER_KEY]]) for r in rows))


def recorded_seeds(root: Path) -> list[int]:
    """Seeds of the drawer world's episodes already in a dataset, in order."""
    return list(recorded_drawers(root))
