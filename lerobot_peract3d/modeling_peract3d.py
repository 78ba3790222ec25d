"""PerAct3DPolicy: RGB-D + calibration + instruction -> next keyframe action, trained with PerAct's action
losses plus the paper's (masked) occupancy/RGB reconstruction.

Data path inside the policy, all on the batch's device and batched over samples and cameras:
  batch --observation.batch_to_points--> world points + colours (geometry)
  --(train: se3_augment, then color_augment if aug_color_prob > 0)--> voxelizer
  --(train, "masked": random_patch_mask)--> network --> losses (forward) | argmax -> ActionCodec.decode (select_action)

The batch contract (keys, shapes, units) is observation.py's: `batch_to_points` reads every observation;
training batches also carry schema.ACTION_KEY (B, 9), the next keyframe.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
from torch import Tensor

from lerobot.policies.pretrained import PreTrainedPolicy

from lerobot_peract3d import schema
from lerobot_peract3d.action_codec import ActionCodec
from lerobot_peract3d.augmentation import AugmentationParams, color_augment, finger_augment, se3_augment
from lerobot_peract3d.configuration_peract3d import PerAct3DConfig
from lerobot_peract3d.losses import action_losses, occupancy_loss, rgb_loss, translation_loss
from lerobot_peract3d.masking import random_patch_mask
from lerobot_peract3d.network import NetworkConfig, NetworkInput, PerAct3DNetwork
from lerobot_peract3d.observation import batch_to_points
from lerobot_peract3d.voxelizer import Voxelizer, VoxelBatch, patch_major_to_ijk, raster_to_patch_major

@dataclass
class Reconstruction:
    """Everything the network predicts for a batch, decoded at every patch (see PerAct3DPolicy.reconstruct).
    Per-voxel tensors are over all G^3 voxels in patch-major order (voxelizer.patch_major_to_raster converts)."""

    voxels: VoxelBatch  # the input grid (before masking)
    hidden: Tensor | None  # (B, P^3) bool: patches hidden from the encoder, or None
    occupancy: Tensor  # (B, G^3) p(voxel occupied) = p(patch occupied) * p(voxel occupied | patch occupied)
    rgb: Tensor  # (B, G^3, 3) predicted colour in (-1, 1)
    translation_log_probs: Tensor  # (B, G^3) log p(next gripper position in voxel)
    action: Tensor  # (B, 9) the decoded action, as select_action


class PerAct3DPolicy(PreTrainedPolicy):
    config_class = PerAct3DConfig
    name = "peract3d"

    def __init__(self, config: PerAct3DConfig, dataset_stats: dict | None = None, dataset_meta=None, **kwargs):
        super().__init__(config)
        if config.input_features:
            config.validate_features()
        if dataset_meta is not None:
            config.adopt_dataset(dataset_meta)
        config.fill_defaults()
        self.voxelizer = Voxelizer(config.scene_bounds, config.voxel_size, config.patch_size)
        self.codec = ActionCodec(config.scene_bounds, config.voxel_size, config.rotation_resolution_deg)
        self.model = PerAct3DNetwork(NetworkConfig.from_policy_config(config, self.codec.num_rotation_bins))
        self.aug_params = AugmentationParams.from_policy_config(config)

    # ---------------------------------------------------------------- LeRobot API
    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, **kwargs):
        """LeRobot's loader, with a plain "not found" for a missing local checkpoint folder (LeRobot would try
        it as a Hub repo id and fail on its syntax)."""
        from huggingface_hub.utils import HFValidationError, validate_repo_id

        path = str(pretrained_name_or_path)
        if not os.path.isdir(path):
            try:
                validate_repo_id(path)
            except HFValidationError:
                raise FileNotFoundError(f"checkpoint folder {path} not found (nor is it a Hub repo id)") from None
        return super().from_pretrained(pretrained_name_or_path, **kwargs)

    @classmethod
    def _load_as_safetensor(cls, model, model_file: str, map_location: str, strict: bool):
        """Always strict: weights that do not match config.json would leave layers silently random."""
        from lerobot.utils.device_utils import resolve_safetensors_device
        from safetensors.torch import load_model

        missing, unexpected = load_model(model, model_file, strict=False,
                                         device=resolve_safetensors_device(map_location))
        missing, unexpected = sorted(missing), sorted(unexpected)
        if missing or unexpected:
            raise ValueError(f"{model_file} does not match its config.json: {len(missing)} weights missing "
                             f"{missing[:5]}, {len(unexpected)} unexpected {unexpected[:5]}; the config's sizes "
                             f"(e.g. self_attn_layers) must be those the checkpoint was trained with; a checkpoint "
                             f"with a `decoder` field: python -m lerobot_peract3d.upgrade_checkpoint")
        return model

    def generate_model_card(self, dataset_repo_id, model_type, license, tags, cfg=None, dataset_meta=None):
        """LeRobot's card plus the paper, this config's Table I row and the lerobot-eval command."""
        from lerobot_peract3d.cards import model_card_section

        card = super().generate_model_card(dataset_repo_id, model_type, license,
                                           list(tags or []) + ["peract3d", "voxel", "rgbd"], cfg, dataset_meta)
        card.text = card.text + model_card_section(self.config, getattr(self.config, "repo_id", None))
        return card

    def get_optim_params(self) -> dict:
        return self.parameters()

    def reset(self) -> None:
        """Nothing is cached between steps: each call predicts the next keyframe from the current frame."""

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        return self.select_action(batch)[:, None]  # (B, 1, 9)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """(B, 9) next keyframe action (`_decode`).

        With inference_shifts K > 1 the K copies of the scene run as one batch: a sub-patch shift changes which
        patch and offset a point falls in, so the copies err differently, and their median translation drops
        a copy's outlier (measured on the validation demos: docs/results/inference_shifts.md)."""
        points, colors, valid, proprio, tasks = self._observation(batch)
        k = self.config.inference_shifts
        shifts = self._view_shifts().to(points)  # (K, 3) metres; K = 1: no shift
        if k > 1:  # the copies as one batch, copy-major: (K * B, ...)
            points = (points[None] + shifts[:, None, None]).flatten(0, 1)  # (K * B, N, 3)
            colors, valid, proprio, tasks = colors.repeat(k, 1, 1), valid.repeat(k, 1), proprio.repeat(k, 1), tasks * k
        out = self._run_network(self.voxelizer(points, colors, valid), None, proprio, tasks, offset_patch=None,
                                recon=False, top_patches=self.config.inference_patches)
        return self._decode(out, shifts)

    @torch.no_grad()
    def reconstruct(self, batch: dict[str, Tensor], hidden: Tensor | None = None) -> Reconstruction:
        """Decode every patch of the grid: occupancy and RGB of all G^3 voxels (the paper's Fig. 2) and the
        translation distribution. hidden (B, P^3) bool hides those patches from the encoder (masked
        reconstruction); None shows every occupied patch, as select_action's first copy sees the scene.
        Call it in eval mode (dropout stays active in train mode). Costs ~G^3 x 4 floats per sample."""
        cfg = self.config
        points, colors, valid, proprio, tasks = self._observation(batch)
        vox = self.voxelizer(points, colors, valid)
        b, n, p3 = vox.batch_size, vox.num_patches, cfg.patch_size**3
        if hidden is not None and hidden.shape != (b, n):
            raise ValueError(f"hidden must be (B={b}, P^3={n}) bool; got {tuple(hidden.shape)}")
        hidden = None if hidden is None else hidden.to(points.device)
        out = self._run_network(vox.with_every_patch(), hidden, proprio, tasks, offset_patch=None, recon=True)
        occ = torch.sigmoid(out.occupancy_patch).reshape(b * n, 1) * torch.sigmoid(out.occupancy_voxel)
        return Reconstruction(voxels=vox, hidden=hidden, occupancy=occ.reshape(b, n * p3),
                              rgb=out.rgb.reshape(b, n * p3, 3), translation_log_probs=out.translation_log_probs(),
                              action=self._decode(out, torch.zeros(1, 3, device=points.device)))

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        cfg = self.config
        points, colors, valid, proprio, tasks = self._observation(batch)
        if schema.ACTION_KEY not in batch:
            raise KeyError(f"training batch has no {schema.ACTION_KEY!r} (the next keyframe action)")
        action = batch[schema.ACTION_KEY].to(points.device, torch.float32)
        if action.dim() == 3 and action.shape[1] == 1:  # (B, 1, 9) if someone asks for delta indices [0]
            action = action[:, 0]
        elif action.dim() == 1:
            action = action[None]
        self.codec.check(action)
        if self.training and cfg.augment:
            points, action = se3_augment(points, action, cfg.scene_bounds, self.aug_params)
            if cfg.aug_color_prob > 0:
                colors = color_augment(points, colors, cfg.scene_bounds, self.aug_params)
            if cfg.aug_finger_m > 0:
                proprio = finger_augment(proprio, self.aug_params)
        vox = self.voxelizer(points, colors, valid)
        hidden = None
        if self.training and cfg.reconstruction == "masked":
            hidden = random_patch_mask(vox.batch_size, vox.num_patches, cfg.mask_ratio, cfg.mask_sample_fraction,
                                       device=points.device)
        target = self.codec.encode(action)
        p3 = cfg.patch_size**3
        target_id = raster_to_patch_major(target.voxel, vox.grid, vox.patch)  # (B,) patch-major voxel ids
        target_patch, target_offset = target_id // p3, target_id % p3
        recon = cfg.reconstruction != "none"
        out = self._run_network(vox, hidden, proprio, tasks, offset_patch=target_patch, recon=recon)

        # the samples the action losses average over: all, or the unmasked ones (mask_scope "reconstruction")
        kept, scale = None, 1.0
        if hidden is not None and cfg.mask_scope == "reconstruction":
            unmasked = ~hidden.any(-1)  # (B,)
            if unmasked.any():
                kept = unmasked
            else:  # every sample masked (batch 1): the action losses are an exact 0 with a graph
                scale = 0.0

        def pick(t: Tensor) -> Tensor:
            return t if kept is None else t[kept]
        terms = {"translation": translation_loss(pick(out.translation_patch), pick(out.translation_offset),
                                                 pick(target_patch), pick(target_offset))}
        terms.update(action_losses(pick(out.rotation), pick(out.gripper), pick(out.collision), pick(target.rotation),
                                   pick(target.gripper), pick(target.collision)))
        if scale != 1.0:
            terms = {k: v * scale for k, v in terms.items()}
        if recon:
            w = cfg.occupancy_class_weight
            terms["occupancy"] = occupancy_loss(out.occupancy_patch, vox.patch_occupied, out.occupancy_voxel,
                                                vox.voxel_occupied, cfg.patch_occupancy_class_weight, w)
            terms["rgb"] = rgb_loss(out.rgb, vox.voxel_rgb, vox.voxel_occupied, w)
        weights = {"translation": cfg.translation_loss_weight, "rotation": cfg.rotation_loss_weight,
                   "gripper": cfg.gripper_loss_weight, "collision": cfg.collision_loss_weight,
                   "occupancy": cfg.occupancy_loss_weight, "rgb": cfg.rgb_loss_weight}
        loss = sum(weights[k] * v for k, v in terms.items())

        with torch.no_grad():
            info = {k: float(v) for k, v in terms.items()}
            best_patch = out.translation_patch.argmax(-1)
            info["translation_patch_accuracy"] = float((best_patch == target_patch).float().mean())
            info["translation_offset_accuracy"] = float((out.translation_offset.argmax(-1) == target_offset).float().mean())
            info["rotation_accuracy"] = float((out.rotation.argmax(-1) == target.rotation).float().mean())
            info["gripper_accuracy"] = float((out.gripper.argmax(-1) == target.gripper).float().mean())
            info["collision_accuracy"] = float((out.collision.argmax(-1) == target.collision).float().mean())
            info["occupied_patches_per_sample"] = float(vox.patch_occupied.sum()) / vox.batch_size
            if recon:
                pred, true = out.occupancy_patch > 0, vox.patch_occupied
                info["patch_occupancy_iou"] = float((pred & true).sum() / (pred | true).sum().clamp(min=1))
                pred, true = out.occupancy_voxel > 0, vox.voxel_occupied
                info["voxel_occupancy_iou"] = float((pred & true).sum() / (pred | true).sum().clamp(min=1))
            if hidden is not None:
                info["masked_samples"] = float(hidden.any(-1).float().mean())
        return loss, info

    # ---------------------------------------------------------------- internals
    def _run_network(self, vox: VoxelBatch, hidden: Tensor | None, proprio: Tensor, tasks: list[str], *,
                     offset_patch: Tensor | None, recon: bool, top_patches: int | None = None):
        """The network on a voxelized batch: the encoder sees the occupied rows not hidden; with `recon`, every
        row is reconstructed and the patch occupancy returned."""
        visible = vox.patch_occupied[vox.patch_sample, vox.patch_id]  # (V,) all True but in with_every_patch()
        if hidden is not None:
            visible = visible & ~hidden[vox.patch_sample, vox.patch_id]
        recon_rows = torch.arange(vox.patch_id.numel(), device=proprio.device) if recon else None
        inputs = NetworkInput(patch_features=vox.patch_features, patch_sample=vox.patch_sample, patch_id=vox.patch_id,
                              visible=visible, hidden=hidden, proprio=proprio, texts=tasks)
        return self.model(inputs, offset_patch=offset_patch, top_patches=top_patches, occupancy=recon,
                          recon_rows=recon_rows)

    def _view_shifts(self) -> Tensor:
        """(K, 3) select_action's shifts, metres: zero, then half a patch along every axis with the signs of a
        tetrahedron's corners (with 5 copies every axis is shifted both ways)."""
        signs = torch.tensor([[0, 0, 0], [1, 1, 1], [-1, -1, 1], [-1, 1, -1], [1, -1, -1]], dtype=torch.float32)
        return signs[: self.config.inference_shifts] * self.voxelizer.voxel_size() * (self.config.patch_size / 2)

    def _decode(self, out, shifts: Tensor) -> Tensor:
        """(K * B) copies' network outputs, copy-major, and their (K, 3) shifts -> (B, 9) actions.

        Translation: per copy `_translation` (the best voxel's centre, or the window's mean), shifted back, the
        median over copies, kept inside the scene bounds. Rotation, gripper, collision: the argmax of the copies'
        summed log-probabilities."""
        k = shifts.shape[0]
        b = out.rotation.shape[0] // k
        best = out.best_voxel()  # (K * B,) patch-major voxel ids
        xyz = (self._translation(out, best).view(k, b, 3) - shifts[:, None]).median(0).values  # (B, 3)

        def vote(logits: Tensor) -> Tensor:  # (K * B, ..., n) -> (B, ...)
            return logits.log_softmax(-1).view(k, b, *logits.shape[1:]).sum(0).argmax(-1)

        ijk = patch_major_to_ijk(best[:b], self.config.voxel_size, self.config.patch_size)  # (B, 3)
        action = self.codec.decode(ijk, vote(out.rotation), vote(out.gripper), vote(out.collision))
        lo, hi = torch.tensor(self.config.scene_bounds, device=xyz.device).view(2, 3)
        action[:, schema.ACTION_SLICES["position"]] = torch.minimum(torch.maximum(xyz, lo), hi)  # shifted back inside
        return action

    def _translation(self, out, best: Tensor) -> Tensor:
        """(B, 3) world position from log p(voxel) over the candidate patches' voxels and the best one's id (B,):
        the centre of that voxel, or with translation_window_cm = r > 0 the probability-weighted mean of the
        voxels within r of it. Why: a bar's grasp line is a ridge of nearly equal voxels, and its argmax lands
        anywhere along it (docs/results/translation_window.md)."""
        cfg = self.config
        centre = self.codec.voxel_centre(patch_major_to_ijk(best, cfg.voxel_size, cfg.patch_size))
        if cfg.translation_window_cm == 0:
            return centre  # (B, 3)
        ids = out.candidate_voxel_ids()  # (B, K p^3)
        xyz = self.codec.voxel_centre(patch_major_to_ijk(ids, cfg.voxel_size, cfg.patch_size).flatten(0, 1))
        xyz = xyz.view(*ids.shape, 3)  # (B, K p^3, 3)
        near = (xyz - centre[:, None]).norm(dim=-1) <= cfg.translation_window_cm / 100 + 1e-6  # the best included
        weights = out.candidate_log_probs().flatten(1).masked_fill(~near, float("-inf")).softmax(-1)  # (B, K p^3)
        return (weights[..., None] * xyz).sum(1)

    def _observation(self, batch: dict) -> tuple[Tensor, Tensor, Tensor, Tensor, list[str]]:
        obs = batch_to_points(batch, self.config, next(self.parameters()).device)
        return obs.points, obs.colors, obs.valid, obs.proprio, obs.tasks
