"""The network's output -> the 9-D keyframe action: the one place `select_action` and `reconstruct` decode.

Sizes: S shifted copies of the scene (copy-major rows: S * B), K candidate patches per row, p^3 voxels a patch.
The network picks each row's most likely candidate voxel (`NetworkOutput.best_candidate`, read by its rotation
head); here every candidate's position is computed once, the translation is taken from them, shifted back and
combined over copies, and the other heads vote.
"""

from __future__ import annotations

import torch
from torch import Tensor

from lerobot_peract3d.action_codec import ActionCodec
from lerobot_peract3d.network import NetworkOutput
from lerobot_peract3d.voxelizer import patch_major_to_ijk

# the signs of the copies' shifts: none, then the corners of a tetrahedron (with 5 copies every axis both ways)
SHIFT_SIGNS = ((0, 0, 0), (1, 1, 1), (-1, -1, 1), (-1, 1, -1), (1, -1, -1))


def view_shifts(copies: int, voxel_edge_m: Tensor, patch_size: int) -> Tensor:
    """(S, 3) select_action's shifts of the scene, metres: zero, then half a patch along every axis."""
    signs = torch.tensor(SHIFT_SIGNS[:copies], dtype=torch.float32)
    return signs * voxel_edge_m * (patch_size / 2)


def candidate_voxel_ids(out: NetworkOutput) -> Tensor:
    """(B, K p^3) patch-major ids of the candidate patches' voxels, in candidate_log_probs' order."""
    p3 = out.translation_offset.shape[-1]
    offsets = torch.arange(p3, device=out.offset_patches.device)
    return (out.offset_patches[..., None] * p3 + offsets).flatten(1)


def full_translation_log_probs(out: NetworkOutput) -> Tensor:
    """(B, G^3) log p(voxel) over patch-major voxel ids; needs candidates at every patch (top_patches=None)."""
    if out.offset_patches is None or out.offset_patches.shape[1] != out.translation_patch.shape[1]:
        raise ValueError("translation offsets were not computed at every patch (pass top_patches=None)")
    lp = out.candidate_log_probs
    return lp.gather(1, out.offset_patches.argsort(1)[..., None].expand_as(lp)).flatten(1)


def decode_actions(out: NetworkOutput, shifts: Tensor, codec: ActionCodec, cfg) -> Tensor:
    """(S * B) copies' outputs, copy-major, and their (S, 3) shifts -> (B, 9) actions.

    Translation: per copy `translations` (the best voxel's centre, or the window's mean), shifted back, the
    median over copies, kept inside the scene bounds. Rotation, gripper, collision: the argmax of the copies'
    summed log-probabilities."""
    s = shifts.shape[0]
    b = out.rotation.shape[0] // s
    xyz = (translations(out, codec, cfg).view(s, b, 3) - shifts[:, None]).median(0).values  # (B, 3)
    lo, hi = torch.tensor(cfg.scene_bounds, device=xyz.device).view(2, 3)

    def vote(logits: Tensor) -> Tensor:  # (S * B, ..., n) -> (B, ...)
        return logits.log_softmax(-1).view(s, b, *logits.shape[1:]).sum(0).argmax(-1)

    return torch.cat([torch.minimum(torch.maximum(xyz, lo), hi), codec.bins_to_quaternion(vote(out.rotation)),
                      vote(out.gripper).float()[:, None], vote(out.collision).float()[:, None]], -1)


def translations(out: NetworkOutput, codec: ActionCodec, cfg) -> Tensor:
    """(B, 3) world positions from log p(voxel) over the candidate patches' voxels: the centre of the best one,
    or with translation_window_cm = r > 0 the probability-weighted mean of the voxels within r of it. Why: a bar's
    grasp line is a ridge of nearly equal voxels, and its argmax lands anywhere along it
    (docs/results/translation_window.md)."""
    ids = candidate_voxel_ids(out)  # (B, K p^3)
    xyz = codec.voxel_centre(patch_major_to_ijk(ids, cfg.voxel_size, cfg.patch_size).flatten(0, 1))
    xyz = xyz.view(*ids.shape, 3)  # (B, K p^3, 3)
    rows = torch.arange(ids.shape[0], device=ids.device)
    centre = xyz[rows, out.best_candidate]  # (B, 3)
    if cfg.translation_window_cm == 0:
        return centre
    near = (xyz - centre[:, None]).norm(dim=-1) <= cfg.translation_window_cm / 100 + 1e-6  # the best included
    weights = out.candidate_log_probs.flatten(1).masked_fill(~near, float("-inf")).softmax(-1)  # (B, K p^3)
    return (weights[..., None] * xyz).sum(1)
