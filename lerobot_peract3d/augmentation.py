"""PerAct's SE(3) augmentation, applied to the fused point cloud and the keyframe action together.

Per sample: translate by U(-t, t) m per axis and rotate about world z by a multiple of `yaw_step_deg` within
+-`yaw_deg`, about the keyframe gripper position (so the rotation moves the scene, not the target voxel).
Candidates whose new action position leaves the grid are rejected; after `max_tries` rejections a sample is
left as it is. Runs on the points' device, before voxelization.

Colour augmentation (`color_augment`, not PerAct's): a sample is recoloured with probability `color_prob`, each
world-aligned cell of `color_cell_m` getting its own colour transform. The ten demos show one cabinet colour, so
nothing in them tells the decoder that colour is not what finds the handle; recolouring the scene in patches of
object-part size while leaving its geometry alone does. Two transforms: "gain_shift" (a per-channel gain and shift
about the cell's own colour, which keeps a beige part near beige) and "recolor" (the cell's mean colour moved to
one drawn from the whole RGB cube, the colours about it rescaled, so shading and edges inside the cell stay). With
`color_cell_min_m` > 0 each sample draws its cell edge from U(color_cell_min_m, color_cell_m), so a part from a
handle to a whole carcass can change as one.

Finger augmentation (`finger_augment`, not PerAct's): a closed gripper's finger positions move apart or together
by a common U(-finger_m, finger_m) per sample. Where a closed gripper's fingers stop is the held bar's size, and
the demos hold one bar: without this the policy reads "the fingers at 9.4 mm" as "grasped", and on a thicker
bar (the square handles stop them at 15 mm) it grasps again instead of pulling.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from lerobot_peract3d.geometry import quat_multiply, yaw_matrix, yaw_quaternion
from lerobot_peract3d.schema import ACTION_SLICES, FINGER_SCALE, FINGER_TRAVEL_M, PROPRIO_SLICES

COLOR_MODES = ("gain_shift", "recolor")  # color_augment's transforms of a cell


@dataclass
class AugmentationParams:
    """The ranges. Their defaults live in one place, PerAct3DConfig: build this with `from_policy_config`."""

    translation_m: float
    yaw_deg: float
    yaw_step_deg: float
    max_tries: int
    color_prob: float
    color_cell_m: float
    color_gain: float
    color_shift: float
    finger_m: float
    color_mode: str
    color_cell_min_m: float

    @classmethod
    def from_policy_config(cls, config) -> "AugmentationParams":
        return cls(config.aug_translation_m, config.aug_yaw_deg, config.aug_yaw_step_deg, config.aug_max_tries,
                   config.aug_color_prob, config.aug_color_cell_m, config.aug_color_gain, config.aug_color_shift,
                   config.aug_finger_m, config.aug_color_mode, config.aug_color_cell_min_m)


def se3_augment(points: Tensor, action: Tensor, bounds, params: AugmentationParams,
                generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
    """points (B, N, 3), action (B, 9) -> augmented copies (the inputs are not modified)."""
    b, dev, tries = points.shape[0], points.device, max(1, params.max_tries)
    pos, quat = action[:, ACTION_SLICES["position"]], action[:, ACTION_SLICES["quaternion"]]
    t = (torch.rand(b, tries, 3, generator=generator, device=dev) * 2 - 1) * params.translation_m  # (B, T, 3)
    n_steps = int(round(params.yaw_deg / params.yaw_step_deg)) if params.yaw_step_deg > 0 else 0
    k = torch.randint(-n_steps, n_steps + 1, (b, tries), generator=generator, device=dev)  # (B, T)
    yaw = k.to(points.dtype) * math.radians(params.yaw_step_deg)
    lo = torch.tensor(bounds[:3], device=dev, dtype=points.dtype)
    hi = torch.tensor(bounds[3:], device=dev, dtype=points.dtype)
    new_pos = pos[:, None] + t  # (B, T, 3)
    ok = ((new_pos >= lo) & (new_pos < hi - 1e-6)).all(-1)  # (B, T)
    first = ok.to(torch.uint8).argmax(1)  # (B,) first accepted try (0 when none)
    found = ok.any(1).to(points.dtype)  # (B,) 0 -> identity
    rows = torch.arange(b, device=dev)
    t_sel = t[rows, first] * found[:, None]  # (B, 3)
    yaw_sel = yaw[rows, first] * found  # (B,)
    rot = yaw_matrix(yaw_sel)  # (B, 3, 3)
    centre = pos[:, None, :]  # (B, 1, 3)
    new_points = ((points - centre) @ rot.transpose(1, 2)).add_(centre).add_(t_sel[:, None])  # (B, N, 3)
    new_action = action.clone()
    new_action[:, ACTION_SLICES["position"]] = pos + t_sel
    new_action[:, ACTION_SLICES["quaternion"]] = quat_multiply(yaw_quaternion(yaw_sel), quat)
    return new_points, new_action


def color_augment(points: Tensor, colors: Tensor, bounds, params: AugmentationParams,
                  generator: torch.Generator | None = None, valid: Tensor | None = None) -> Tensor:
    """points (B, N, 3) world metres, colors (B, N, 3) in [-1, 1], valid (B, N) or None (all valid) -> recoloured
    copy of colors.

    In [0, 1] units, per channel and per cell: "gain_shift" makes a colour c clamp(g c + s, 0, 1) with
    g ~ U(1 - gain, 1 + gain), s ~ U(-shift, shift); "recolor" makes it clamp(t + g (c - m), 0, 1), m the mean colour
    of the cell's valid points inside the bounds and t ~ U(0, 1). `color_cell_m` <= 0 means one cell, one transform
    per sample."""
    b, dev, dt = points.shape[0], points.device, colors.dtype
    lo = torch.tensor(bounds[:3], device=dev, dtype=points.dtype)
    hi = torch.tensor(bounds[3:], device=dev, dtype=points.dtype)
    finest = params.color_cell_min_m if params.color_cell_min_m > 0 else params.color_cell_m
    per_axis = (((hi - lo) / finest).ceil().long().clamp(min=1) if params.color_cell_m > 0
                else torch.ones(3, dtype=torch.long, device=dev))  # (3,) cells per axis at the finest edge
    cells = int(per_axis.prod())
    apply = torch.rand(b, generator=generator, device=dev) < params.color_prob  # (B,)
    edge = None  # (B,) each sample's cell edge, when it is drawn
    if params.color_cell_min_m > 0:
        edge = params.color_cell_min_m + torch.rand(b, generator=generator, device=dev, dtype=points.dtype) * (
            params.color_cell_m - params.color_cell_min_m)
    if params.color_mode == "gain_shift":
        gain = 1 + (torch.rand(b, cells, 3, generator=generator, device=dev) * 2 - 1) * params.color_gain  # (B, M, 3)
        shift = (torch.rand(b, cells, 3, generator=generator, device=dev) * 2 - 1) * params.color_shift
    elif params.color_mode == "recolor":
        target = torch.rand(b, cells, 3, generator=generator, device=dev)  # (B, M, 3) the cells' new mean colours
        gain = 1 + (torch.rand(b, cells, 3, generator=generator, device=dev) * 2 - 1) * params.color_gain
    else:
        raise ValueError(f"color_mode must be one of {COLOR_MODES}; got {params.color_mode!r}")
    out = colors.clone()
    rows = apply.nonzero().flatten()  # (A,) the samples to recolour
    if rows.numel():
        if cells > 1:
            # cell indices as floats: exact small integers, half the memory traffic of int64
            last = (per_axis - 1).to(points.dtype)
            scaled = (points[rows] - lo) / (params.color_cell_m if edge is None else edge[rows, None, None])
            ijk = torch.minimum(scaled.floor_().clamp_(min=0), last)  # (A, N, 3)
            cell = ((ijk[..., 0] * last[1].add(1) + ijk[..., 1]) * last[2].add(1) + ijk[..., 2]).long()  # (A, N)
        else:
            cell = torch.zeros(rows.numel(), points.shape[1], dtype=torch.long, device=dev)
        at = (cell + rows[:, None] * cells).flatten()  # (A N,) rows of the (B M, 3) tables
        g = gain.reshape(-1, 3).to(dt).index_select(0, at).reshape(rows.numel(), -1, 3)  # (A, N, 3)
        if params.color_mode == "gain_shift":
            s = shift.reshape(-1, 3).to(dt).index_select(0, at).reshape(rows.numel(), -1, 3)
            # g (c + 1) / 2 + s, clamped to [0, 1], back to [-1, 1]: the same operations, in place
            out[rows] = g.mul_(colors[rows] + 1).div_(2).add_(s).clamp_(0, 1).mul_(2).sub_(1)
        else:
            c = (colors[rows] + 1) / 2  # (A, N, 3) in [0, 1]
            inside = ((points[rows] >= lo) & (points[rows] < hi)).all(-1)  # (A, N)
            w = (inside if valid is None else inside & valid[rows].bool()).to(dt)
            sums = torch.zeros(b * cells, 3, dtype=dt, device=dev).index_add_(
                0, at, (c * w[..., None]).reshape(-1, 3))  # (B M, 3), as the tables
            counts = torch.zeros(b * cells, dtype=dt, device=dev).index_add_(0, at, w.reshape(-1))
            mean = (sums / counts.clamp(min=1)[:, None]).index_select(0, at).reshape(c.shape)  # (A, N, 3)
            t = target.reshape(-1, 3).to(dt).index_select(0, at).reshape(c.shape)
            out[rows] = g.mul_(c - mean).add_(t).clamp_(0, 1).mul_(2).sub_(1)
    return out


def finger_augment(proprio: Tensor, params: AugmentationParams, generator: torch.Generator | None = None) -> Tensor:
    """proprio (B, 4) as `observation.batch_to_points` builds it -> a copy whose closed grippers' fingers (left
    in [0, travel], right in [-travel, 0]) are moved by +-delta, delta ~ U(-finger_m, finger_m) m per sample."""
    b, dev = proprio.shape[0], proprio.device
    delta = (torch.rand(b, generator=generator, device=dev, dtype=proprio.dtype) * 2 - 1) * params.finger_m  # (B,)
    delta = delta * (proprio[:, PROPRIO_SLICES['gripper_open']] < 0.5) * FINGER_SCALE  # open grippers keep theirs
    travel = FINGER_TRAVEL_M * FINGER_SCALE
    out = proprio.clone()
    left, right = PROPRIO_SLICES["fingers"].start, PROPRIO_SLICES["fingers"].start + 1
    out[:, left] = (proprio[:, left] + delta).clamp(0.0, travel)
    out[:, right] = (proprio[:, right] - delta).clamp(-travel, 0.0)
    return out
