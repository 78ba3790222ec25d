"""A LeRobot batch -> the fused point cloud the voxelizer takes: the one place that reads cameras, depth and
calibration (the policy, its benchmarks and the dataset inspector all call `batch_to_points`).

Batch contract (after LeRobot's processors), for every cam in config.cameras (each camera its own H x W):
  schema.rgb_key(cam)         float (B, 3, H, W) in [0, 1] (uint8 is divided by 255)
  schema.depth_key(cam)       float (B, 1, H, W) in config.depth_unit (the eval env's (B, H, W, 1) goes through
                              its env processor); schema.DEPTH_SCALE_KEY, where present, gives metres per unit instead
  schema.intrinsics_key(cam)  (B, 9) or (B, 3, 3); schema.extrinsics_key(cam) (B, 16) or (B, 4, 4) cam-to-world, OpenCV
  schema.STATE_KEY            (B, 11), layout schema.STATE_SLICES
  "task"                      list[str] (a single str is accepted)
Unbatched single frames ((3, H, W), (9,), (11,), ...) get a batch dimension of 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from lerobot_peract3d import schema
from lerobot_peract3d.configuration_peract3d import PerAct3DConfig
from lerobot_peract3d.geometry import as_matrices, check_calibration, depth_to_world_points, valid_depth_mask

# A sample whose median valid depth, all cameras together, is nearer than this is depth in another unit than
# declared (metres read as millimetres put every point within millimetres of its camera, and a camera inside
# the workspace then passes the in-workspace check): refused, never rescaled
MIN_MEDIAN_DEPTH_M = 0.02
DEPTH_CHECK_STRIDE = 8  # the check reads every 8th pixel per axis
WORKSPACE_CHECK_STRIDE = 8  # the workspace check reads every 8th point first


@dataclass
class PointObservation:
    points: Tensor  # (B, N, 3) world metres, N = cameras x H x W
    colors: Tensor  # (B, N, 3) in [-1, 1]
    valid: Tensor  # (B, N) bool: a real depth return
    proprio: Tensor  # (B, schema.PROPRIO_DIM) PerAct's proprio, layout schema.PROPRIO_SLICES
    tasks: list[str]  # B instructions


def batch_to_points(batch: dict, cfg: PerAct3DConfig, device: torch.device | str = "cpu") -> PointObservation:
    """A LeRobot batch (see the module docstring) -> the fused point cloud, proprio and instructions, on `device`.
    Cameras of one image size are back-projected in one batched call. Raises, naming the key or camera, on
    anything unusable. `cfg.cameras` None fuses every camera the batch has RGB, depth and calibration for."""
    cameras = _required_cameras(batch, cfg)
    _check_scene_bounds(batch, cfg)
    metres_per_unit = _depth_scale(batch, cfg, device)  # (B or 1, 1, 1, 1)
    views = {cam: _camera_view(batch, cam, metres_per_unit, device) for cam in cameras}
    sizes = {cam: v.rgb.shape[0] for cam, v in views.items()}
    if len(set(sizes.values())) != 1:
        raise ValueError(f"the cameras hold different batch sizes: {sizes}")
    b = sizes[cameras[0]]
    _check_depth_scale({cam: v.depth for cam, v in views.items()}, cfg, batch, b)
    points, colors, valid = _fuse(views, cfg.max_depth_m)
    _check_workspace(points, valid, views, cfg, batch)
    return PointObservation(points=points, colors=colors, valid=valid, proprio=_proprio(batch, b, device),
                            tasks=_tasks(batch, b))


@dataclass
class _CameraView:
    rgb: Tensor  # (B, 3, H, W) float in [0, 1]
    depth: Tensor  # (B, 1, H, W) metres
    intrinsics: Tensor  # (B, 3, 3)
    extrinsics: Tensor  # (B, 4, 4) camera-to-world


def _required_cameras(batch: dict, cfg: PerAct3DConfig) -> list[str]:
    """The cameras to fuse, once every key they and the state need is in the batch."""
    cameras = cfg.cameras if cfg.cameras is not None else schema.rgbd_cameras(batch)
    if not cameras:
        raise KeyError(f"batch has no camera with RGB, depth and calibration (have {sorted(batch)})")
    required = [k for cam in cameras for k in (schema.rgb_key(cam), schema.depth_key(cam), schema.intrinsics_key(cam),
                                              schema.extrinsics_key(cam))] + [schema.STATE_KEY]
    for key in required:
        if key not in batch:
            raise KeyError(f"batch is missing {key!r} (peract3d reads {required})")
    return list(cameras)


def _check_scene_bounds(batch: dict, cfg: PerAct3DConfig) -> None:
    """An env that declares its world's workspace (schema.SCENE_BOUNDS_KEY) must be the policy's: another world's
    scene in this grid would be a wrong answer, not an error."""
    if schema.SCENE_BOUNDS_KEY not in batch:
        return
    declared = torch.as_tensor(batch[schema.SCENE_BOUNDS_KEY], dtype=torch.float64).reshape(-1, 6)
    mine = torch.tensor(cfg.scene_bounds, dtype=torch.float64)
    if not torch.allclose(declared, mine.expand_as(declared), atol=1e-6, rtol=0):
        tasks = batch.get("task")
        raise ValueError(
            f"the env's world spans scene bounds {declared[0].tolist()} ({schema.SCENE_BOUNDS_KEY}), the policy was "
            f"trained on {list(cfg.scene_bounds)}: a policy of another world (its instructions: "
            f"{(cfg.instructions or ['unknown'])[:5]}; the env's: {tasks if isinstance(tasks, str) else list(tasks or [])[:1]}). "
            f"Evaluate it in the world it was trained in")


def _camera_view(batch: dict, cam: str, metres_per_unit: Tensor, dev) -> _CameraView:
    """One camera's images and calibration, checked: RGB in [0, 1], depth in metres."""
    rgb = _image(batch[schema.rgb_key(cam)], 3, schema.rgb_key(cam)).to(dev)  # (B, 3, H, W)
    if rgb.dtype == torch.uint8:
        rgb = rgb.float() / 255.0
    depth = _image(batch[schema.depth_key(cam)], 1, schema.depth_key(cam)).to(dev, torch.float32)
    if rgb.shape[0] != depth.shape[0] or rgb.shape[-2:] != depth.shape[-2:]:
        raise ValueError(f"{schema.rgb_key(cam)} has shape {tuple(rgb.shape)} but {schema.depth_key(cam)} "
                         f"has {tuple(depth.shape)}: image and depth must be the same size")
    b = rgb.shape[0]
    if b == 0:
        raise ValueError(f"{schema.rgb_key(cam)} holds an empty batch (batch size 0)")
    if not _all_finite(rgb):
        raise ValueError(f"{schema.rgb_key(cam)} holds non-finite values (NaN or inf)")
    k = as_matrices(batch[schema.intrinsics_key(cam)], 3, schema.intrinsics_key(cam), b).to(dev)
    t = as_matrices(batch[schema.extrinsics_key(cam)], 4, schema.extrinsics_key(cam), b).to(dev)
    check_calibration(k, t, rgb.shape[-2], rgb.shape[-1], schema.intrinsics_key(cam), schema.extrinsics_key(cam))
    return _CameraView(rgb=rgb.float(), depth=depth * metres_per_unit, intrinsics=k, extrinsics=t)


def _fuse(views: dict[str, _CameraView], max_depth_m: float) -> tuple[Tensor, Tensor, Tensor]:
    """Every camera's world points, colours in [-1, 1] and validity, (B, N, ...) in `views`' order; cameras of one
    H x W are back-projected together."""
    b = next(iter(views.values())).rgb.shape[0]
    points, colors, valid = [], [], []
    for group in _cameras_by_size(views):
        c, (h, w) = len(group), views[group[0]].rgb.shape[-2:]
        depth = torch.stack([views[cam].depth for cam in group], 1).reshape(b * c, 1, h, w)  # (B*C, 1, H, W)
        k = torch.stack([views[cam].intrinsics for cam in group], 1).flatten(0, 1)  # (B*C, 3, 3)
        t = torch.stack([views[cam].extrinsics for cam in group], 1).flatten(0, 1)  # (B*C, 4, 4)
        points.append(depth_to_world_points(depth, k, t).reshape(b, c * h * w, 3))  # (B, C*H*W, 3)
        valid.append(valid_depth_mask(depth, max_depth_m).reshape(b, c * h * w))
        rgb = torch.stack([views[cam].rgb for cam in group], 1).permute(0, 1, 3, 4, 2)  # (B, C, H, W, 3) view
        # 2 x - 1 written straight into the point order: the permute needs no copy of its own
        scaled = torch.mul(rgb, 2.0, out=torch.empty(b, c, h, w, 3, dtype=rgb.dtype, device=rgb.device)).sub_(1.0)
        colors.append(scaled.reshape(b, c * h * w, 3))  # [-1, 1]
    if len(points) == 1:  # one image size: no concatenation copy
        return points[0], colors[0], valid[0]
    return torch.cat(points, 1), torch.cat(colors, 1), torch.cat(valid, 1)  # (B, N, ...)


def _check_workspace(points: Tensor, valid: Tensor, views: dict[str, _CameraView], cfg: PerAct3DConfig,
                     batch: dict) -> None:
    """Every sample has a valid point inside the scene bounds; else an error with each camera's counts."""
    lo = torch.tensor(cfg.scene_bounds[:3], device=points.device)
    hi = torch.tensor(cfg.scene_bounds[3:], device=points.device)

    def usable_points(step: int) -> Tensor:
        return valid[:, ::step] & ((points[:, ::step] >= lo) & (points[:, ::step] < hi)).all(-1)

    # every 8th point first: a sample with a usable point there has one; only the others need the full test
    if usable_points(WORKSPACE_CHECK_STRIDE).any(-1).all():
        return
    usable = usable_points(1)
    empty = (~usable.any(-1)).nonzero().flatten()
    if not empty.numel():
        return
    i = int(empty[0])
    order = [cam for group in _cameras_by_size(views) for cam in group]
    counts, start = [], 0
    for cam in order:  # the points' camera order
        n = views[cam].rgb.shape[-2] * views[cam].rgb.shape[-1]
        counts.append((cam, int(valid[i, start:start + n].sum()), int(usable[i, start:start + n].sum())))
        start += n
    raise ValueError(
        f"sample {i} has no valid depth point inside the workspace {tuple(cfg.scene_bounds)}: per camera, "
        + ", ".join(f"{schema.depth_key(cam)}: {nv} valid pixels, {nu} in the workspace" for cam, nv, nu in counts)
        + f" (depth all zero, negative or NaN, depth in another unit than {_declared_unit(batch, cfg)}, or extrinsics "
        "that put the cameras elsewhere)")


def _proprio(batch: dict, b: int, dev) -> Tensor:
    """(B, 4) PerAct's proprio from the state: gripper open, the two fingers (scaled), time."""
    state = batch[schema.STATE_KEY].to(dev, torch.float32)
    if state.dim() == 1:
        state = state[None]
    if state.shape != (b, schema.STATE_DIM):
        raise ValueError(f"{schema.STATE_KEY} must be (B={b}, {schema.STATE_DIM}); got {tuple(state.shape)}")
    if not torch.isfinite(state).all():
        raise ValueError(f"{schema.STATE_KEY} holds non-finite values (NaN or inf)")
    sl = schema.STATE_SLICES
    return torch.cat([state[:, sl["gripper_open"]], state[:, sl["fingers"]] * schema.FINGER_SCALE,
                      state[:, sl["time"]]], -1)


def _tasks(batch: dict, b: int) -> list[str]:
    """The B instructions (one string is every sample's)."""
    if "task" not in batch:
        raise KeyError("batch has no 'task' (the language instruction, list[str]); LeRobot datasets and envs "
                       "provide it: check the dataset's tasks or the env's task_description")
    tasks = batch["task"]
    if tasks is None or (not isinstance(tasks, str) and any(not isinstance(t, str) for t in tasks)):
        raise ValueError(f"'task' must be an instruction string or a list of them; got {tasks!r}")
    tasks = [tasks] if isinstance(tasks, str) else list(tasks)
    if len(tasks) == 1 and b > 1:
        tasks = tasks * b
    if len(tasks) != b:
        raise ValueError(f"'task' has {len(tasks)} instructions for a batch of {b}")
    return tasks


def _image(x: Tensor, channels: int, key: str) -> Tensor:
    """(B, C, H, W), or one unbatched (C, H, W) frame -> (B, C, H, W). One layout, the dataset's: the eval env's
    channel-last depth is made channel-first by its env processor (sim.env_config.DepthChannelFirstStep)."""
    if not isinstance(x, Tensor):
        x = torch.as_tensor(np.asarray(x))
    if x.dim() == 3:
        x = x[None]
    if x.dim() == 4 and x.shape[1] == channels:
        return x
    hint = ""
    if x.dim() == 4 and x.shape[-1] == channels:
        hint = (" (this is channel-last, as gym envs send images: run the env's processors first, as lerobot-eval "
                "does: RobosuiteDrawerEnv().get_env_processors())")
    raise ValueError(f"{key} must be (B, {channels}, H, W), or ({channels}, H, W) for one frame; got shape "
                     f"{tuple(x.shape)}{hint}")


def _check_depth_scale(depths: dict[str, Tensor], cfg: PerAct3DConfig, batch: dict, b: int) -> None:
    step = DEPTH_CHECK_STRIDE
    sample = torch.cat([d[..., ::step, ::step].reshape(b, -1) for d in depths.values()], 1)  # (B, n) metres
    sample = sample.masked_fill(~valid_depth_mask(sample, cfg.max_depth_m), float("nan"))
    median = sample.nanmedian(1).values  # (B,) NaN where a sample has no valid depth (refused below)
    near = (median < MIN_MEDIAN_DEPTH_M).nonzero().flatten()
    if near.numel():
        i = int(near[0])
        raise ValueError(f"sample {i}'s median depth over all cameras is {float(median[i]) * 1000:.2f} mm with "
                         f"{_declared_unit(batch, cfg)}: the depth maps are in another unit than declared (metres read as millimetres?). "
                         f"Read the dataset as the policy was trained (its config's depth_unit), or declare the unit")


def _declared_unit(batch: dict, cfg: PerAct3DConfig) -> str:
    """Where this batch's depth unit comes from, for error messages."""
    return f"the batch's {schema.DEPTH_SCALE_KEY}" if schema.DEPTH_SCALE_KEY in batch else f"depth_unit={cfg.depth_unit!r}"


def _cameras_by_size(views: dict[str, _CameraView]) -> list[list[str]]:
    """The cameras grouped by image size, groups in order of their first camera."""
    groups: dict[tuple[int, int], list[str]] = {}
    for cam, view in views.items():
        groups.setdefault(tuple(view.rgb.shape[-2:]), []).append(cam)
    return list(groups.values())


def _depth_scale(batch: dict, cfg: PerAct3DConfig, device) -> Tensor:
    """Metres per depth unit, (B or 1, 1, 1, 1): the batch's own declaration, else cfg.depth_unit."""
    if schema.DEPTH_SCALE_KEY in batch:
        scale = torch.as_tensor(batch[schema.DEPTH_SCALE_KEY], dtype=torch.float32, device=device).reshape(-1)
        if not (torch.isfinite(scale).all() and (scale > 0).all()):
            raise ValueError(f"{schema.DEPTH_SCALE_KEY} must be positive metres per depth unit; got {scale.tolist()}")
        return scale.view(-1, 1, 1, 1)
    if cfg.depth_unit not in schema.DEPTH_UNITS:
        raise ValueError(f"the depth unit is not known (depth_unit={cfg.depth_unit!r}): set the config's depth_unit "
                         f"to one of {tuple(schema.DEPTH_UNITS)}, or build the policy from the dataset's metadata")
    return torch.full((1, 1, 1, 1), schema.DEPTH_UNITS[cfg.depth_unit], device=device)


def _all_finite(x: Tensor) -> bool:
    """torch.isfinite(x).all(), in one reduction where it is true: a sum is finite unless an element is not,
    or finite elements overflow it, in which case the elementwise test decides."""
    return bool(torch.isfinite(x.sum())) or bool(torch.isfinite(x).all())
