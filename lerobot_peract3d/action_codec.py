"""The 9-D keyframe action <-> PerAct's discrete targets.

Action layout (schema.ACTION_NAMES): x, y, z (world m), qx, qy, qz, qw, gripper_open, ignore_collision.
Targets: the voxel containing the position, three euler-xyz angles rounded to the nearest of 72 `resolution_deg`
bins centred on multiples of 5 deg (PerAct's rounding: grasps are often axis-aligned, e.g. roll 180 deg, and
flooring put those on a bin edge, where noise flips the class) of the grasp's canonical mirror
(`gripper_symmetry`),
gripper open (2 classes), ignore collision (2 classes). Euler conversions go through scipy's Rotation; they
are off the hot path (a handful of rows per batch).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial.transform import Rotation
from torch import Tensor

from lerobot_peract3d import schema
from lerobot_peract3d.gripper_symmetry import canonical_grasp


@dataclass
class ActionTargets:
    voxel: Tensor  # (B, 3) long voxel index triple (i, j, k) along (x, y, z)
    flat_index: Tensor  # (B,) long raster index (i * G + j) * G + k
    rotation: Tensor  # (B, 3) long euler-xyz bins
    gripper: Tensor  # (B,) long: 1 = open
    collision: Tensor  # (B,) long: 1 = ignore collisions


def normalize_quaternion(q: np.ndarray) -> np.ndarray:
    """Unit xyzw quaternions (N, 4) with the sign fixed so that w >= 0, as PerAct."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[:, 3:4] < 0, -q, q)


class ActionCodec:
    """Encodes keyframe actions to classification targets and decodes argmax predictions to actions."""

    def __init__(self, bounds, grid: int, resolution_deg: float):
        if abs(360.0 / resolution_deg - round(360.0 / resolution_deg)) > 1e-6:
            raise ValueError(f"rotation resolution {resolution_deg} deg must divide 360")
        self.bounds = tuple(float(x) for x in bounds)
        self.grid = grid
        self.resolution_deg = float(resolution_deg)
        self.num_rotation_bins = int(round(360.0 / resolution_deg))

    def grid_origin_and_voxel(self, device) -> tuple[Tensor, Tensor]:
        """(3,) the grid's lower corner and (3,) a voxel's edge per axis, metres, float64."""
        lo = torch.tensor(self.bounds[:3], dtype=torch.float64, device=device)
        hi = torch.tensor(self.bounds[3:], dtype=torch.float64, device=device)
        return lo, (hi - lo) / self.grid

    def check(self, action: Tensor) -> None:
        """Raise a ValueError that names the problem for NaN, non-unit quaternions or positions off the grid."""
        if action.dim() != 2 or action.shape[-1] != schema.ACTION_DIM:
            raise ValueError(f"action must be (B, {schema.ACTION_DIM}) {schema.ACTION_NAMES}; got {tuple(action.shape)}")
        bad = ~torch.isfinite(action).all(-1)
        if bad.any():
            raise ValueError(f"action has NaN/inf values in rows {bad.nonzero().flatten().tolist()}")
        norm = action[:, schema.ACTION_SLICES["quaternion"]].norm(dim=-1)
        bad = (norm - 1).abs() > schema.QUAT_NORM_TOLERANCE
        if bad.any():
            raise ValueError(f"action quaternion (qx, qy, qz, qw) is not unit length in rows "
                             f"{bad.nonzero().flatten().tolist()}: norms {norm[bad].tolist()}")
        lo = torch.tensor(self.bounds[:3], dtype=action.dtype, device=action.device)
        hi = torch.tensor(self.bounds[3:], dtype=action.dtype, device=action.device)
        pos = action[:, :3]
        bad = ((pos < lo) | (pos >= hi)).any(-1)
        if bad.any():
            raise ValueError(f"action position outside the workspace bounds {self.bounds} in rows "
                             f"{bad.nonzero().flatten().tolist()}: {pos[bad].tolist()}")

    def encode(self, action: Tensor) -> ActionTargets:
        """action (B, 9) -> ActionTargets on the action's device."""
        self.check(action)
        dev = action.device
        lo, res = self.grid_origin_and_voxel(dev)
        voxel = torch.floor((action[:, :3].double() - lo) / res).long().clamp_(0, self.grid - 1)  # (B, 3)
        flat = (voxel[:, 0] * self.grid + voxel[:, 1]) * self.grid + voxel[:, 2]
        quat = normalize_quaternion(action[:, schema.ACTION_SLICES["quaternion"]].detach().double().cpu().numpy())
        rot = canonical_grasp(Rotation.from_quat(quat))  # the gripper's half-turn symmetry: one branch
        euler = rot.as_euler("xyz", degrees=True) % 360.0  # (B, 3) in [0, 360)
        bins = np.round(euler / self.resolution_deg).astype(np.int64) % self.num_rotation_bins
        return ActionTargets(
            voxel=voxel, flat_index=flat,
            rotation=torch.from_numpy(bins).to(dev),
            gripper=(action[:, schema.ACTION_SLICES["gripper_open"]] > 0.5).long(),
            collision=(action[:, schema.ACTION_SLICES["ignore_collision"]] > 0.5).long(),
        )

    def voxel_centre(self, voxel: Tensor) -> Tensor:
        """(B, 3) voxel indices -> (B, 3) world centres (float32)."""
        lo, res = self.grid_origin_and_voxel(voxel.device)
        return (lo + (voxel.double() + 0.5) * res).float()

    def bins_to_quaternion(self, bins: Tensor) -> Tensor:
        """(B, 3) euler-xyz bins -> (B, 4) unit xyzw quaternions (w >= 0) at the bin centres."""
        deg = bins.detach().cpu().double().numpy() * self.resolution_deg
        quat = normalize_quaternion(Rotation.from_euler("xyz", deg, degrees=True).as_quat())
        return torch.from_numpy(quat).float().to(bins.device)

    def action_from_classes(self, voxel: Tensor, rotation: Tensor, gripper: Tensor, collision: Tensor) -> Tensor:
        """Classes -> (B, 9) action: voxel centre, bin-centre quaternion, gripper and collision as 0/1 (encode's
        inverse up to the bins; the policy's own decoding is decoding.decode_actions)."""
        return torch.cat([
            self.voxel_centre(voxel), self.bins_to_quaternion(rotation),
            gripper.float()[:, None], collision.float()[:, None],
        ], dim=-1)
