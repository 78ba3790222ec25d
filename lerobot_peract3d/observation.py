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

FINGER_SCALE = 25.0  # robosuite Panda finger qpos spans ~[0, 0.04] m: scaled to ~[0, 1]
# A sample whose median valid depth, all cameras together, is nearer than this is depth in another unit than
# declared (metres read as millimetres put every point within millimetres of its camera, and a camera inside
# the workspace then passes the in-workspace check): refused, never rescaled
MIN_MEDIAN_DEPTH_M = 0.02
DEPTH_CHECK_STRIDE = 8  # the check reads every 8th pixel per axis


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
    cameras = cfg.cameras if cfg.cameras is not None else schema.rgbd_cameras(batch)
    if not cameras:
        raise KeyError(f"batch has no camera with RGB, depth and calibration (have {sorted(batch)})")
    required = [k for cam in cameras for k in (schema.rgb_key(cam), schema.depth_key(cam), schema.intrinsics_key(cam),
                                              schema.extrinsics_key(cam))] + [schema.STATE_KEY]
    for key in required:
        if key not in batch:
            raise KeyError(f"batch is missing {key!r} (peract3d reads {required})")
    dev = device
    metres_per_unit = _depth_scale(batch, cfg, dev)  # (B or 1, 1, 1, 1)
    lo = torch.tensor(cfg.scene_bounds[:3], device=dev)
    hi = torch.tensor(cfg.scene_bounds[3:], device=dev)
    rgbs, depths, ks, ts = {}, {}, {}, {}
    for cam in cameras:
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
        if not torch.isfinite(rgb).all():
            raise ValueError(f"{schema.rgb_key(cam)} holds non-finite values (NaN or inf)")
        ks[cam] = as_matrices(batch[schema.intrinsics_key(cam)], 3, schema.intrinsics_key(cam), b).to(dev)
        ts[cam] = as_matrices(batch[schema.extrinsics_key(cam)], 4, schema.extrinsics_key(cam), b).to(dev)
        check_calibration(ks[cam], ts[cam], rgb.shape[-2], rgb.shape[-1], schema.intrinsics_key(cam),
                          schema.extrinsics_key(cam))
        rgbs[cam], depths[cam] = rgb.float(), depth * metres_per_unit
    sizes = {cam: rgbs[cam].shape[0] for cam in cameras}
    if len(set(sizes.values())) != 1:
        raise ValueError(f"the cameras hold different batch sizes: {sizes}")
    b = rgbs[cameras[0]].shape[0]
    _check_depth_scale(depths, cfg, batch, b)
    groups = _cameras_by_size(cameras, rgbs)  # cameras of one H x W, back-projected together
    points, valid, colors = [], [], []
    for group in groups:
        c, (h, w) = len(group), rgbs[group[0]].shape[-2:]
        depth = torch.stack([depths[cam] for cam in group], 1).reshape(b * c, 1, h, w)  # (B*C, 1, H, W)
        k = torch.stack([ks[cam] for cam in group], 1).flatten(0, 1)  # (B*C, 3, 3)
        t = torch.stack([ts[cam] for cam in group], 1).flatten(0, 1)  # (B*C, 4, 4)
        points.append(depth_to_world_points(depth, k, t).reshape(b, c * h * w, 3))  # (B, C*H*W, 3)
        valid.append(valid_depth_mask(depth, cfg.max_depth_m).reshape(b, c * h * w))
        rgb = torch.stack([rgbs[cam] for cam in group], 1)  # (B, C, 3, H, W)
        colors.append(rgb.permute(0, 1, 3, 4, 2).reshape(b, c * h * w, 3) * 2.0 - 1.0)  # [-1, 1]
    order = [cam for group in groups for cam in group]  # the points' camera order
    points, valid, colors = torch.cat(points, 1), torch.cat(valid, 1), torch.cat(colors, 1)  # (B, N, ...)
    usable = valid & ((points >= lo) & (points < hi)).all(-1)
    empty = (~usable.any(-1)).nonzero().flatten()
    if empty.numel():
        i = int(empty[0])
        counts, start = [], 0
        for cam in order:
            n = rgbs[cam].shape[-2] * rgbs[cam].shape[-1]
            counts.append((cam, int(valid[i, start:start + n].sum()), int(usable[i, start:start + n].sum())))
            start += n
        raise ValueError(
            f"sample {i} has no valid depth point inside the workspace {tuple(cfg.scene_bounds)}: per camera, "
            + ", ".join(f"{schema.depth_key(cam)}: {nv} valid pixels, {nu} in the workspace" for cam, nv, nu in counts)
            + f" (depth all zero, negative or NaN, depth in another unit than {_declared_unit(batch, cfg)}, or extrinsics that put the "
            "cameras elsewhere)")

    state = batch[schema.STATE_KEY].to(dev, torch.float32)
    if state.dim() == 1:
        state = state[None]
    if state.shape != (b, schema.STATE_DIM):
        raise ValueError(f"{schema.STATE_KEY} must be (B={b}, {schema.STATE_DIM}); got {tuple(state.shape)}")
    if not torch.isfinite(state).all():
        raise ValueError(f"{schema.STATE_KEY} holds non-finite values (NaN or inf)")
    sl = schema.STATE_SLICES
    proprio = torch.cat([state[:, sl["gripper_open"]], state[:, sl["fingers"]] * FINGER_SCALE,
                         state[:, sl["time"]]], -1)  # (B, 4) PerAct's proprio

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
    return PointObservation(points=points, colors=colors, valid=valid, proprio=proprio, tasks=tasks)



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


def _cameras_by_size(cameras: list[str], rgbs: dict[str, Tensor]) -> list[list[str]]:
    """The cameras grouped by image size, groups in order of their first camera."""
    groups: dict[tuple[int, int], list[str]] = {}
    for cam in cameras:
        groups.setdefault(tuple(rgbs[cam].shape[-2:]), []).append(cam)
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
