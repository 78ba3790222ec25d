"""A LeRobot batch -> the fused point cloud the voxelizer takes: the one place that reads cameras, depth and
calibration (the policy, its benchmarks and the dataset inspector all call `batch_to_points`).

Batch contract (after LeRobot's processors), for every cam in config.cameras:
  schema.rgb_key(cam)         float (B, 3, H, W) in [0, 1] (uint8 is divided by 255)
  schema.depth_key(cam)       float (B, 1, H, W) metres (the eval env's (B, H, W, 1) goes through its env processor)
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
PROPRIO_GRIPPER_OPEN, PROPRIO_FINGERS = 0, slice(1, 3)  # PointObservation.proprio's layout (then time)
MILLIMETRE_HINT = 20.0  # a typical depth above this many "metres" may be millimetres (LeRobot's default unit)
DEPTH_UNIT_PIXEL_STRIDE = 8  # the unit test reads every 8th pixel per axis: 1/64 of the depth is plenty


@dataclass
class PointObservation:
    points: Tensor  # (B, N, 3) world metres, N = cameras x H x W
    colors: Tensor  # (B, N, 3) in [-1, 1]
    valid: Tensor  # (B, N) bool: a real depth return
    proprio: Tensor  # (B, 4) PerAct's proprio: gripper open, two fingers, time
    tasks: list[str]  # B instructions


def batch_to_points(batch: dict, cfg: PerAct3DConfig, device: torch.device | str = "cpu") -> PointObservation:
    """A LeRobot batch (see the module docstring) -> the fused point cloud, proprio and instructions, on `device`.
    Every camera is back-projected in one batched call. Raises, naming the key or camera, on anything unusable."""
    for key in cfg.required_input_keys():
        if key not in batch:
            raise KeyError(f"batch is missing {key!r} (peract3d reads {cfg.required_input_keys()})")
    dev = device
    rgbs, depths, ks, ts = [], [], [], []
    for cam in cfg.cameras:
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
        ks.append(as_matrices(batch[schema.intrinsics_key(cam)], 3, schema.intrinsics_key(cam), b).to(dev))
        ts.append(as_matrices(batch[schema.extrinsics_key(cam)], 4, schema.extrinsics_key(cam), b).to(dev))
        check_calibration(ks[-1], ts[-1], rgb.shape[-2], rgb.shape[-1], schema.intrinsics_key(cam),
                          schema.extrinsics_key(cam))
        rgbs.append(rgb.float())
        depths.append(depth)
    b = rgbs[0].shape[0]
    shapes = {tuple(r.shape) for r in rgbs}
    if len(shapes) != 1:
        raise ValueError(f"all cameras must share one image size and batch size; got {sorted(shapes)}")
    c, (h, w) = len(cfg.cameras), rgbs[0].shape[-2:]
    depth = torch.stack(depths, 1).reshape(b * c, 1, h, w)  # (B*C, 1, H, W)
    k, t = torch.stack(ks, 1).flatten(0, 1), torch.stack(ts, 1).flatten(0, 1)  # (B*C, 3, 3), (B*C, 4, 4)
    lo = torch.tensor(cfg.scene_bounds[:3], device=dev)
    hi = torch.tensor(cfg.scene_bounds[3:], device=dev)

    def cloud(d: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        pts = depth_to_world_points(d, k, t).reshape(b, c * h * w, 3)  # (B, C*H*W, 3)
        ok = valid_depth_mask(d, cfg.max_depth_m).reshape(b, c * h * w)
        return pts, ok, ok & ((pts >= lo) & (pts < hi)).all(-1)  # points, valid, in the workspace

    points, valid, usable = cloud(depth)
    if _maybe_millimetres(depths):
        mm = cloud(depth * 1e-3)
        if int(mm[2].sum()) > int(usable.sum()):  # millimetres put more of the scene in the workspace
            points, valid, usable = mm
    empty = (~usable.any(-1)).nonzero().flatten()
    if empty.numel():
        i = int(empty[0])
        per_cam = usable[i].reshape(c, h * w).sum(-1).tolist()
        per_cam_valid = valid[i].reshape(c, h * w).sum(-1).tolist()
        raise ValueError(
            f"sample {i} has no valid depth point inside the workspace {tuple(cfg.scene_bounds)}: per camera, "
            + ", ".join(f"{schema.depth_key(cam)}: {nv} valid pixels, {nu} in the workspace"
                        for cam, nv, nu in zip(cfg.cameras, per_cam_valid, per_cam))
            + " (depth all zero, negative or NaN, or extrinsics that put the cameras elsewhere)")
    colors = torch.stack(rgbs, 1).permute(0, 1, 3, 4, 2).reshape(b, c * h * w, 3) * 2.0 - 1.0  # [-1, 1]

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


def _maybe_millimetres(depths: list[Tensor]) -> bool:
    """LeRobot reads depth in millimetres unless told `depth_output_unit="m"`: a typical depth above
    MILLIMETRE_HINT "metres" may be millimetres, and `batch_to_points` then keeps whichever unit puts more of the
    scene inside the workspace. The unit is judged over all cameras together (LeRobot converts every depth key
    alike): one camera alone can legitimately read hundreds of metres, the far plane, when it sees only sky."""
    step = DEPTH_UNIT_PIXEL_STRIDE
    sample = torch.cat([d[..., ::step, ::step].reshape(-1) for d in depths])
    sample = sample[torch.isfinite(sample) & (sample > 0)]
    return bool(sample.numel()) and float(sample.median()) > MILLIMETRE_HINT
