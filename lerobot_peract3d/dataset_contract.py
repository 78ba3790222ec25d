"""What a LeRobot dataset (or env) declares for peract3d, resolved into a policy config: the cameras, the
workspace and the depth unit (`resolve_config`).

Read from LeRobot's own metadata, never guessed from the data: the cameras from the features, the scene bounds
from the action feature's info (schema.SCENE_BOUNDS_INFO), the depth unit from LeRobot's `depth_unit` feature
info and its reader's conversion. The config declares; this module fills what it leaves to the dataset.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from lerobot_peract3d import schema

UNIT_RATIO_TOLERANCE = 1e-3  # LeRobot rescales the stats by exactly 1000 or 1: anything else is not its doing


class DatasetContractError(ValueError):
    """A dataset that lacks, or contradicts, what peract3d must know about it; the message says how to fix it."""


def resolve_config(config, dataset_meta=None) -> None:
    """Fill a PerAct3DConfig's cameras, scene bounds and depth unit from its features and the dataset, where it
    leaves them None; without a dataset, the drawer world's rig, workspace and metres (what its eval env sends)."""
    if config.input_features:
        check_features(config)
    if dataset_meta is not None:
        adopt_dataset(config, dataset_meta)
    if config.cameras is None:
        config.cameras = list(schema.CAMERAS)
    if config.scene_bounds is None:
        config.scene_bounds = list(schema.WORKSPACE_BOUNDS)
    if config.depth_unit is None:
        config.depth_unit = "m"


def check_features(config) -> None:
    """Pick the cameras (all that have RGB, depth and calibration, unless named) and check the dataset/env
    provides each one's RGB, depth and calibration, and the state."""
    have = config.input_features or {}
    if config.cameras is None:
        config.cameras = schema.rgbd_cameras(have)
        if not config.cameras:
            raise ValueError(
                f"the dataset/env features have no camera with RGB, depth and calibration (peract3d needs, per "
                f"camera C: {schema.rgb_key('C')}, {schema.depth_key('C')}, {schema.intrinsics_key('C')}, "
                f"{schema.extrinsics_key('C')}); have {sorted(have)}")
    missing = [k for k in config.required_input_keys() if k not in have]
    if missing:
        raise ValueError(f"peract3d needs input features {missing}, missing from the dataset/env features "
                         f"(have {sorted(have)}); cameras with all four: {schema.rgbd_cameras(have)}. The policy "
                         f"fuses cameras {config.cameras} (a checkpoint's, when fine-tuning): any set of the "
                         f"dataset's cameras trains the same network, so pass --policy.cameras='[...]' to choose")
    for cam in config.cameras:
        for key, n in ((schema.intrinsics_key(cam), 9), (schema.extrinsics_key(cam), 16)):
            shape = tuple(have[key].shape)
            if math.prod(shape) != n:
                raise ValueError(f"{key} must hold {n} floats; the features declare shape {shape}")
    state = tuple(have[schema.STATE_KEY].shape)
    if state != (schema.STATE_DIM,):
        raise ValueError(f"{schema.STATE_KEY} must be ({schema.STATE_DIM},) {schema.STATE_NAMES}; the features "
                         f"declare {state}")
    if config.output_features and schema.ACTION_KEY in config.output_features:
        shape = tuple(config.output_features[schema.ACTION_KEY].shape)
        if shape != (schema.ACTION_DIM,):
            raise ValueError(f"{schema.ACTION_KEY} must be ({schema.ACTION_DIM},) {schema.ACTION_NAMES}; got {shape}")


def adopt_dataset(config, dataset_meta) -> None:
    """Take the scene bounds and the depth unit from a LeRobot dataset's metadata where not set, and its
    instructions.
    A set value that contradicts the dataset is refused: other bounds than the dataset records (a checkpoint of
    another world or workspace: its grid would span another box), another depth unit (read 1000x off). Actions
    are fitted on a labeled dataset only."""
    if config.objective == "policy" and not schema.is_labeled(dataset_meta.features):
        raise DatasetContractError(
            f"the dataset at {getattr(dataset_meta, 'root', '?')} is unlabeled (no {schema.ACTION_KEY!r} feature; its "
            f"frames: {schema.UNLABELED_MEANING}), so no action can be fitted on it. Pretrain its reconstruction with "
            f"--policy.objective=pretrain (configs/pretrain_drawer.json), then fine-tune on a labeled dataset with "
            f"--policy.path=<pretraining>/checkpoints/last/pretrained_model --policy.objective=policy")
    if config.scene_bounds is None:
        config.scene_bounds = dataset_scene_bounds(dataset_meta.features)
    elif recorded_scene_bounds(dataset_meta.features) not in (None, list(config.scene_bounds)):
        raise DatasetContractError(
            f"scene_bounds={list(config.scene_bounds)} (from --policy.scene_bounds or a checkpoint's config), but the "
            f"dataset records {recorded_scene_bounds(dataset_meta.features)}: a policy of another world or workspace "
            f"would voxelize the wrong box. Drop --policy.scene_bounds, or record or import the dataset with the "
            f"bounds you want (its instructions: {sorted(dataset_instructions(dataset_meta))[:5]}; the policy's: "
            f"{(config.instructions or [])[:5]})")
    config.instructions = dataset_instructions(dataset_meta)  # a fine-tuned checkpoint's are its new dataset's
    unit = reader_depth_unit(dataset_meta, [schema.depth_key(cam) for cam in config.resolved_cameras()])
    if config.depth_unit is not None and config.depth_unit != unit:
        raise ValueError(f"depth_unit={config.depth_unit!r} (from --policy.depth_unit or a checkpoint's config), "
                         f"but LeRobot's reader returns this dataset's depth in {unit!r}: drop --policy.depth_unit, "
                         f"or read with --dataset.depth_output_unit={config.depth_unit}")
    config.depth_unit = unit


def dataset_scene_bounds(features: dict) -> list[float]:
    """The workspace a dataset records in its action feature's info."""
    where = schema.bounds_feature(features)
    bounds = schema.bounds_info(features).get(schema.SCENE_BOUNDS_INFO)
    if bounds is None and _recorder_schema_version(features) in (1, 2):
        return list(schema.WORKSPACE_BOUNDS)  # the recorder's fixed workspace, before datasets recorded it
    if bounds is None:
        raise DatasetContractError(
            f"the dataset records no scene bounds (features[{where!r}]['info'][{schema.SCENE_BOUNDS_INFO!r}] "
            f"in meta/info.json): add them there as [x_min, y_min, z_min, x_max, y_max, z_max] in world metres, or "
            f"pass --policy.scene_bounds='[...]'")
    try:
        return schema.check_scene_bounds(bounds, f"features[{where!r}]['info'][{schema.SCENE_BOUNDS_INFO!r}]")
    except ValueError as e:
        raise DatasetContractError(str(e)) from None


def recorded_scene_bounds(features: dict) -> list[float] | None:
    """The dataset's scene bounds, or None where it records none."""
    try:
        return dataset_scene_bounds(features)
    except DatasetContractError:
        return None


def dataset_instructions(dataset_meta) -> list[str]:
    """The dataset's instructions (LeRobot's tasks), sorted."""
    tasks = getattr(dataset_meta, "tasks", None)
    return sorted(str(t) for t in tasks.index) if tasks is not None else []


def _recorder_schema_version(features: dict) -> int | None:
    for cam in schema.rgbd_cameras(features):
        marker = (features[schema.intrinsics_key(cam)].get("info") or {})
        if marker.get("schema") == schema.SCHEMA_NAME:
            return marker.get("schema_version")
    return None


def stored_depth_unit(features: dict, key: str) -> str:
    """The unit a depth feature's frames are stored in, from LeRobot's `depth_unit` info."""
    ft = features.get(key)
    if ft is None:
        raise DatasetContractError(f"the dataset has no depth feature {key!r}")
    info = ft.get("info") or {}
    if not info.get("is_depth_map"):
        raise DatasetContractError(f"{key} is not marked as a depth map: set features[{key!r}]['info']"
                                   f"['is_depth_map'] = true in meta/info.json")
    unit = info.get("depth_unit")
    if unit is None:
        raise DatasetContractError(
            f"{key} declares no depth unit: set features[{key!r}]['info']['depth_unit'] to \"m\" or \"mm\" in "
            f"meta/info.json (LeRobot's writer records it for new datasets; float depth is metres, integer "
            f"depth millimetres by LeRobot's convention)")
    if unit not in schema.DEPTH_UNITS:
        raise DatasetContractError(f"{key} declares depth_unit {unit!r}; expected one of {tuple(schema.DEPTH_UNITS)}")
    return unit


def reader_depth_unit(dataset_meta, keys: list[str]) -> str:
    """The one unit LeRobot's reader returns the depth features `keys` in: each stored unit, converted to the
    reader's `depth_output_unit`. LeRobot rescales the metadata's in-memory stats to that unit
    (rescale_depth_stats) and leaves meta/stats.json in the stored one, so their ratio is exactly the conversion."""
    import numpy as np

    stats = getattr(dataset_meta, "stats", None) or {}
    disk_path = Path(dataset_meta.root) / "meta" / "stats.json"
    disk = json.loads(disk_path.read_text()) if disk_path.is_file() else {}
    units = {}
    for key in keys:
        stored = stored_depth_unit(dataset_meta.features, key)
        if key not in stats or key not in disk:
            raise DatasetContractError(
                f"{key} has no depth statistics (meta/stats.json), so the unit LeRobot's reader returns it in cannot "
                f"be known: pass --policy.depth_unit set to the reader's --dataset.depth_output_unit")
        mem = float(np.asarray(stats[key]["max"], dtype=np.float64).reshape(-1)[0])
        raw = float(np.asarray(disk[key]["max"], dtype=np.float64).reshape(-1)[0])
        if raw == 0:
            raise DatasetContractError(f"{key}'s depth is zero everywhere (meta/stats.json max = 0): no depth to read")
        ratio = mem / raw
        match = [u for u, metres in schema.DEPTH_UNITS.items()
                 if abs(ratio * metres / schema.DEPTH_UNITS[stored] - 1) < UNIT_RATIO_TOLERANCE]
        if not match:
            raise DatasetContractError(f"{key}'s statistics in memory are {ratio:g}x those in meta/stats.json, which "
                                       f"is no unit conversion LeRobot makes: pass --policy.depth_unit")
        units[key] = match[0]
    if len(set(units.values())) != 1:
        raise DatasetContractError(f"the cameras' depth maps reach the policy in different units {units}; record "
                                   f"them in one unit")
    return next(iter(units.values()))
