"""PerAct's SE(3) augmentation, applied to the fused point cloud and the keyframe action together.

Per sample: translate by U(-t, t) m per axis and rotate about world z by a multiple of `yaw_step_deg` within
+-`yaw_deg`, about the keyframe gripper position (so the rotation moves the scene, not the target voxel).
Candidates whose new action position leaves the grid are rejected; after `max_tries` rejections a sample is
left as it is. Runs on the points' device, before voxelization.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from lerobot_peract3d.geometry import quat_multiply, yaw_matrix, yaw_quaternion


@dataclass
class AugmentationParams:
    """The ranges. Their defaults live in one place, PerAct3DConfig: build this with `from_policy_config`."""

    translation_m: float
    yaw_deg: float
    yaw_step_deg: float
    max_tries: int

    @classmethod
    def from_policy_config(cls, config) -> "AugmentationParams":
        return cls(config.aug_translation_m, config.aug_yaw_deg, config.aug_yaw_step_deg, config.aug_max_tries)


def se3_augment(points: Tensor, action: Tensor, bounds, params: AugmentationParams,
                generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
    """points (B, N, 3), action (B, 9) -> augmented copies (the inputs are not modified)."""
    b, dev, tries = points.shape[0], points.device, max(1, params.max_tries)
    pos, quat = action[:, :3], action[:, 3:7]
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
    new_points = (points - centre) @ rot.transpose(1, 2) + centre + t_sel[:, None]  # (B, N, 3)
    new_action = action.clone()
    new_action[:, :3] = pos + t_sel
    new_action[:, 3:7] = quat_multiply(yaw_quaternion(yaw_sel), quat)
    return new_points, new_action
