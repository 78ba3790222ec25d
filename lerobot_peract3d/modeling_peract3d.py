"""PerAct3DPolicy: RGB-D + calibration + instruction -> next keyframe action, trained with PerAct's action
losses plus the paper's (masked) occupancy/RGB reconstruction.

Data path inside the policy, all on the batch's device and batched over samples and cameras:
  batch --observation.batch_to_points--> world points + colours (geometry)
  --(train: se3_augment, then color_augment if aug_color_prob > 0)--> voxelizer
  --(train, "masked": random_patch_mask)--> network --> losses (forward) | decoding.decode_actions (select_action)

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
from lerobot_peract3d.dataset_contract import resolve_config
from lerobot_peract3d.decoding import decode_actions, full_translation_log_probs, view_shifts
from lerobot_peract3d.losses import action_losses, occupancy_loss, rgb_loss, translation_loss
from lerobot_peract3d.masking import random_patch_mask
from lerobot_peract3d.network import NetworkConfig, NetworkInput, PerAct3DNetwork
from lerobot_peract3d.observation import batch_to_points
from lerobot_peract3d.voxelizer import Voxelizer, VoxelBatch, raster_to_patch_major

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
        resolve_config(config, dataset_meta)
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
        """Always strict: weights that do not match config.json would leave layers silently random. The config
        includes any --policy override (fine-tuning on another grid, say): a weight of another shape is named."""
        from lerobot.utils.device_utils import resolve_safetensors_device
        from safetensors import safe_open
        from safetensors.torch import load_model

        with safe_open(model_file, "pt") as f:
            stored = {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}
        own = {k: tuple(v.shape) for k, v in model.state_dict().items()}
        reshaped = sorted(k for k in stored.keys() & own.keys() if stored[k] != own[k])
        if reshaped:
            k = reshaped[0]
            raise ValueError(f"{model_file} does not match its config.json: {len(reshaped)} weights of another shape, "
                             f"e.g. {k} is {stored[k]} in the file and {own[k]} for the config's sizes; the grid "
                             f"(voxel_size, patch_size) and network sizes must be those the checkpoint was trained with")

        missing, unexpected = load_model(model, model_file, strict=False,
                                         device=resolve_safetensors_device(map_location))
        missing, unexpected = sorted(missing), sorted(unexpected)
        if missing or unexpected:
            raise ValueError(f"{model_file} does not match its config.json: {len(missing)} weights missing "
                             f"{missing[:5]}, {len(unexpected)} unexpected {unexpected[:5]}; the config's sizes "
                             f"(e.g. self_attn_layers) must be those the checkpoint was trained with")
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
        """(B, 9) next keyframe action (decoding.decode_actions).

        With inference_shifts S > 1 the S copies of the scene run as one batch: a sub-patch shift changes which
        patch and offset a point falls in, so the copies err differently, and their median translation drops
        a copy's outlier (measured on the validation demos: docs/results/inference_shifts.md)."""
        self._refuse_if_pretrained()
        points, colors, valid, proprio, tasks = self._observation(batch)
        s = self.config.inference_shifts
        shifts = view_shifts(s, self.voxelizer.voxel_edge_m(), self.config.patch_size).to(points)  # (S, 3) metres
        if s > 1:  # the copies as one batch, copy-major: (S * B, ...)
            points, colors, valid = self.voxelizer.drop_unreachable(points, colors, valid, float(shifts.abs().max()))
            points = (points[None] + shifts[:, None, None]).flatten(0, 1)  # (S * B, M, 3)
            colors, valid, proprio, tasks = colors.repeat(s, 1, 1), valid.repeat(s, 1), proprio.repeat(s, 1), tasks * s
        out = self._run_network(self.voxelizer(points, colors, valid), None, proprio, tasks, offset_patch=None,
                                recon=False, top_patches=self.config.inference_patches)
        return decode_actions(out, shifts, self.codec, self.config)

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
                              rgb=out.rgb.reshape(b, n * p3, 3), translation_log_probs=full_translation_log_probs(out),
                              action=decode_actions(out, torch.zeros(1, 3, device=points.device), self.codec, cfg))

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        """The training loss (PerAct's action terms, plus reconstruction) and its parts, as LeRobot logs them."""
        cfg = self.config
        if cfg.objective == "pretrain":
            return self._pretraining_loss(batch)
        vox, hidden, proprio, tasks, action = self._training_scene(batch, with_action=True)
        target = self.codec.encode(action)
        p3 = cfg.patch_size**3
        target_id = raster_to_patch_major(target.voxel, vox.grid, vox.patch)  # (B,) patch-major voxel ids
        target_patch, target_offset = target_id // p3, target_id % p3
        recon = cfg.reconstruction != "none"
        out = self._run_network(vox, hidden, proprio, tasks, offset_patch=target_patch, recon=recon)
        terms = self._loss_terms(out, vox, hidden, target, target_patch, target_offset)
        weights = {"translation": cfg.translation_loss_weight, "rotation": cfg.rotation_loss_weight,
                   "gripper": cfg.gripper_loss_weight, "collision": cfg.collision_loss_weight,
                   "occupancy": cfg.occupancy_loss_weight, "rgb": cfg.rgb_loss_weight}
        loss = sum(weights[k] * v for k, v in terms.items())
        with torch.no_grad():
            info = {k: float(v) for k, v in terms.items()}
            info.update(self._training_metrics(out, vox, hidden, target, target_patch, target_offset))
        return loss, info

    def _pretraining_loss(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        """objective "pretrain": the reconstruction terms alone, from the encoder and the patch queries; no action
        is read, so the batch may come from an unlabeled dataset. Augmentation turns the scene about the
        workspace's centre (there is no keyframe to turn it about)."""
        cfg = self.config
        vox, hidden, proprio, tasks, _ = self._training_scene(batch, with_action=False)
        out = self.model.reconstruction(self._network_input(vox, hidden, proprio, tasks),
                                        torch.arange(vox.patch_id.numel(), device=proprio.device))
        terms = self._reconstruction_terms(out, vox)
        loss = cfg.occupancy_loss_weight * terms["occupancy"] + cfg.rgb_loss_weight * terms["rgb"]
        with torch.no_grad():
            info = {k: float(v) for k, v in terms.items()}
            info.update(self._reconstruction_metrics(out, vox))
            if hidden is not None:
                info["masked_samples"] = float(hidden.any(-1).float().mean())
        return loss, info

    def _refuse_if_pretrained(self) -> None:
        if self.config.objective == "pretrain":
            raise RuntimeError(
                "this policy was pretrained (objective='pretrain'): it learned the reconstruction only, and its action "
                "heads are untrained. Fine-tune it on a labeled dataset first: lerobot-train --policy.path=<this "
                "checkpoint> --policy.objective=policy --dataset.repo_id=... --dataset.root=...")

    # ---------------------------------------------------------------- internals
    def _training_scene(self, batch: dict, with_action: bool):
        """A training batch's scene, augmented (in training) and voxelized, the patches a masked sample hides, and
        the next-keyframe action (None without `with_action`)."""
        cfg = self.config
        points, colors, valid, proprio, tasks = self._observation(batch)
        action = self._training_action(batch, points.device) if with_action else None
        if self.training and cfg.augment:
            points, colors, proprio, action = self._augment(points, colors, valid, proprio, action)
        vox = self.voxelizer(points, colors, valid)
        hidden = None
        if self.training and cfg.reconstruction == "masked":
            hidden = random_patch_mask(vox.batch_size, vox.num_patches, cfg.mask_ratio, cfg.mask_sample_fraction,
                                       device=points.device)
        return vox, hidden, proprio, tasks, action

    def _training_action(self, batch: dict, device) -> Tensor:
        """The batch's next-keyframe action as (B, 9), checked."""
        if schema.ACTION_KEY not in batch:
            raise KeyError(f"training batch has no {schema.ACTION_KEY!r} (the next keyframe action); an unlabeled "
                           f"dataset trains with --policy.objective=pretrain only")
        action = batch[schema.ACTION_KEY].to(device, torch.float32)
        if action.dim() == 3 and action.shape[1] == 1:  # (B, 1, 9) if someone asks for delta indices [0]
            action = action[:, 0]
        elif action.dim() == 1:
            action = action[None]
        self.codec.check(action)
        return action

    def _augment(self, points: Tensor, colors: Tensor, valid: Tensor, proprio: Tensor, action: Tensor | None):
        """PerAct's SE(3) augmentation of the scene and its action together, then colour and finger augmentation.
        Without an action (pretraining) the scene turns about the workspace's centre."""
        cfg = self.config
        if action is None:
            centre = torch.tensor(cfg.scene_bounds, dtype=points.dtype, device=points.device).view(2, 3).mean(0)
            pivot = torch.cat([centre, centre.new_tensor([0.0, 0.0, 0.0, 1.0, 1.0, 0.0])]).expand(points.shape[0], -1)
            points, _ = se3_augment(points, pivot, cfg.scene_bounds, self.aug_params)  # action stays None
        else:
            points, action = se3_augment(points, action, cfg.scene_bounds, self.aug_params)
        if cfg.aug_color_prob > 0:
            colors = color_augment(points, colors, cfg.scene_bounds, self.aug_params, valid=valid)
        if cfg.aug_finger_m > 0:
            proprio = finger_augment(proprio, self.aug_params)
        return points, colors, proprio, action

    def _loss_terms(self, out, vox: VoxelBatch, hidden: Tensor | None, target, target_patch: Tensor,
                    target_offset: Tensor) -> dict[str, Tensor]:
        """The unweighted loss terms. The action terms average over every sample, or with mask_scope
        "reconstruction" over the unmasked ones."""
        cfg = self.config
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
        if cfg.reconstruction != "none":
            terms.update(self._reconstruction_terms(out, vox))
        return terms

    def _reconstruction_terms(self, out, vox: VoxelBatch) -> dict[str, Tensor]:
        """Eq. 1 (occupancy, both levels) and eq. 2 (RGB) over every patch row."""
        cfg = self.config
        w = cfg.occupancy_class_weight
        return {"occupancy": occupancy_loss(out.occupancy_patch, vox.patch_occupied, out.occupancy_voxel,
                                            vox.voxel_occupied, cfg.patch_occupancy_class_weight, w),
                "rgb": rgb_loss(out.rgb, vox.voxel_rgb, vox.voxel_occupied, w)}

    def _training_metrics(self, out, vox: VoxelBatch, hidden: Tensor | None, target, target_patch: Tensor,
                          target_offset: Tensor) -> dict[str, float]:
        """Accuracies and reconstruction IoUs for LeRobot's training log."""
        info = {
            "translation_patch_accuracy": float((out.translation_patch.argmax(-1) == target_patch).float().mean()),
            "translation_offset_accuracy": float((out.translation_offset.argmax(-1) == target_offset).float().mean()),
            "rotation_accuracy": float((out.rotation.argmax(-1) == target.rotation).float().mean()),
            "gripper_accuracy": float((out.gripper.argmax(-1) == target.gripper).float().mean()),
            "collision_accuracy": float((out.collision.argmax(-1) == target.collision).float().mean()),
            "occupied_patches_per_sample": float(vox.patch_occupied.sum()) / vox.batch_size,
        }
        if self.config.reconstruction != "none":
            info.update(self._reconstruction_metrics(out, vox))
        if hidden is not None:
            info["masked_samples"] = float(hidden.any(-1).float().mean())
        return info

    @staticmethod
    def _reconstruction_metrics(out, vox: VoxelBatch) -> dict[str, float]:
        """Occupancy IoUs at both levels, for LeRobot's training log."""
        pred, true = out.occupancy_patch > 0, vox.patch_occupied
        info = {"patch_occupancy_iou": float((pred & true).sum() / (pred | true).sum().clamp(min=1))}
        pred, true = out.occupancy_voxel > 0, vox.voxel_occupied
        info["voxel_occupancy_iou"] = float((pred & true).sum() / (pred | true).sum().clamp(min=1))
        return info

    def _run_network(self, vox: VoxelBatch, hidden: Tensor | None, proprio: Tensor, tasks: list[str], *,
                     offset_patch: Tensor | None, recon: bool, top_patches: int | None = None):
        """The network on a voxelized batch: the encoder sees the occupied rows not hidden; with `recon`, every
        row is reconstructed and the patch occupancy returned."""
        recon_rows = torch.arange(vox.patch_id.numel(), device=proprio.device) if recon else None
        return self.model(self._network_input(vox, hidden, proprio, tasks), offset_patch=offset_patch,
                          top_patches=top_patches, occupancy=recon, recon_rows=recon_rows)

    @staticmethod
    def _network_input(vox: VoxelBatch, hidden: Tensor | None, proprio: Tensor, tasks: list[str]) -> NetworkInput:
        """The network's input: the encoder sees the occupied rows not hidden."""
        visible = vox.patch_occupied[vox.patch_sample, vox.patch_id]  # (V,) all True but in with_every_patch()
        if hidden is not None:
            visible = visible & ~hidden[vox.patch_sample, vox.patch_id]
        return NetworkInput(patch_features=vox.patch_features, patch_sample=vox.patch_sample, patch_id=vox.patch_id,
                            visible=visible, hidden=hidden, proprio=proprio, texts=tasks)

    def _observation(self, batch: dict) -> tuple[Tensor, Tensor, Tensor, Tensor, list[str]]:
        obs = batch_to_points(batch, self.config, next(self.parameters()).device)
        return obs.points, obs.colors, obs.valid, obs.proprio, obs.tasks
