"""PerAct's action losses and the paper's reconstruction losses (eqs. 1 and 2), each returned separately.

The network's outputs are hierarchical (see network.py), so are the losses:
- translation: cross-entropy of log p(voxel) = log p(patch) + log p(offset | patch) over all 10^6 voxels, which
  is exactly CE(patch logits, target patch) + CE(offset logits at the target patch, target offset);
- occupancy (eq. 1): the class-weighted BCE applied at both levels of p(voxel) = p(patch) * p(voxel | patch):
  over all patches (is the patch occupied?) and over the voxels of occupied patches; each level has its own
  class-imbalance weight w (weight w on occupied, 1 - w on empty), measured by `suggest_occupancy_weights`;
- RGB (eq. 2): w * squared error on occupied voxels only.
Every term is a weighted mean, independent of batch and grid size, and finite on an empty point cloud (a term
with nothing to average is an exact zero that still carries a graph).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def translation_loss(patch_logits: Tensor, offset_logits: Tensor, target_patch: Tensor,
                     target_offset: Tensor) -> Tensor:
    """patch_logits (B, P^3), offset_logits (B, p^3) at the target patch, targets (B,) -> CE over all voxels."""
    return F.cross_entropy(patch_logits, target_patch) + F.cross_entropy(offset_logits, target_offset)


def action_losses(rotation: Tensor, gripper: Tensor, collision: Tensor, target_rotation: Tensor,
                  target_gripper: Tensor, target_collision: Tensor) -> dict[str, Tensor]:
    """rotation (B, 3, bins) vs (B, 3) -> sum of the 3 euler CEs; gripper/collision (B, 2) vs (B,)."""
    return {
        "rotation": F.cross_entropy(rotation.flatten(0, 1), target_rotation.flatten()) * rotation.shape[1],
        "gripper": F.cross_entropy(gripper, target_gripper),
        "collision": F.cross_entropy(collision, target_collision),
    }


def weighted_bce(logits: Tensor, target: Tensor, w: float) -> Tensor:
    """Eq. 1 as a weighted mean: -[w O log o' + (1 - w)(1 - O) log(1 - o')] / sum of the weights.

    Written with pos_weight = w / (1 - w) times (1 - w), which avoids a per-element weight tensor.
    """
    if not 0.0 < w < 1.0:
        raise ValueError(f"occupancy class weight w must be in (0, 1); got {w}")
    if logits.numel() == 0:
        return logits.sum() * 0.0
    t = target.to(logits.dtype)
    total = F.binary_cross_entropy_with_logits(
        logits, t, pos_weight=torch.tensor(w / (1.0 - w), device=logits.device, dtype=logits.dtype),
        reduction="sum") * (1.0 - w)
    n_occ = t.sum()
    norm = w * n_occ + (1.0 - w) * (t.numel() - n_occ)
    return total / norm.clamp(min=1e-6)


def occupancy_loss(patch_logits: Tensor, patch_target: Tensor, voxel_logits: Tensor, voxel_target: Tensor,
                   w_patch: float, w_voxel: float) -> Tensor:
    """patch_logits/target (B, P^3) over every patch; voxel_logits/target (V, p^3) over occupied patches."""
    return weighted_bce(patch_logits, patch_target, w_patch) + weighted_bce(voxel_logits, voxel_target, w_voxel)


def rgb_loss(pred: Tensor, target: Tensor, occupied: Tensor, w: float) -> Tensor:
    """Eq. 2: w * squared RGB error (summed over channels) averaged over occupied voxels.
    pred/target (..., 3) in (-1, 1), occupied (...) bool."""
    err = (pred - target).pow(2).sum(-1)  # (...)
    n = occupied.sum()
    return w * (err * occupied).sum() / n.clamp(min=1)


def suggest_occupancy_weights(patch_occupied: Tensor, voxel_occupied: Tensor) -> tuple[float, float]:
    """Data-driven w for both levels of eq. 1: the empty fraction of the patches (B, P^3) and of the voxels
    inside occupied patches (V, p^3), so occupied and empty elements weigh the same in total.
    (For a dense 100^3 grid of RLBench open-drawer the empty fraction is ~0.985.)"""
    def frac_empty(x: Tensor) -> float:
        return min(max(1.0 - x.float().mean().item(), 1e-3), 1.0 - 1e-3) if x.numel() else 0.5
    return frac_empty(patch_occupied), frac_empty(voxel_occupied)
