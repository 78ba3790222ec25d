"""PerAct3DConfig: Perceiver-Actor with the paper's masked 3D voxel reconstruction, as a LeRobot policy.

Import-cheap on purpose (the plugin's discovery module imports it): only lerobot's config classes and schema.
The defaults are the recipe of Table I's masked row, so `lerobot-train --policy.type=peract3d` trains that policy:
the paper's sizes (100^3 grid over the dataset's scene bounds, 5^3 patches, 64 latents x 64, 6 self-attention
layers, 5 deg rotation bins) and masking (80% of patches on 50% of samples), plus what the validation seeds chose
(docs/experiments.md): masking from the encoder only, colour and finger augmentation, 3 shifted copies and a 6 cm
translation window at inference, AdamW at lr 1e-3 with a 100-step warm-up and cosine decay over 2500 steps.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig, OptimizerConfig
from lerobot.optim.schedulers import CosineDecayWithWarmupSchedulerConfig

from lerobot_peract3d import schema
from lerobot_peract3d.augmentation import COLOR_MODES

RECONSTRUCTION_MODES = ("none", "full", "masked")
OBJECTIVES = ("policy", "pretrain")
MASK_SCOPES = ("input", "encoder", "reconstruction")
INFERENCE_SHIFTS = (1, 3, 5)  # select_action's copies of the scene: odd, so the median is one of them
MAX_TRANSLATION_WINDOW_CM = 15.0  # 3 patches: the window reads the inference_patches candidates only
# the fields with a set of values, and those with a range: (low, high, "[]" closed or "()" open at each end)
_CHOICES = {"reconstruction": RECONSTRUCTION_MODES, "objective": OBJECTIVES, "mask_scope": MASK_SCOPES,
            "n_obs_steps": (1,),  # the current frame
            "inference_shifts": INFERENCE_SHIFTS, "depth_unit": (None, *schema.DEPTH_UNITS),
            "aug_color_mode": COLOR_MODES}
_RANGES = {"inference_patches": (1, float("inf"), "[)"), "local_readout_dim": (1, float("inf"), "[)"),
           "translation_window_cm": (0.0, MAX_TRANSLATION_WINDOW_CM, "[]"), "aug_color_prob": (0.0, 1.0, "[]"),
           "aug_color_cell_min_m": (0.0, float("inf"), "[)"),
           "aug_color_gain": (0.0, float("inf"), "[)"), "aug_color_shift": (0.0, float("inf"), "[)"),
           "aug_finger_m": (0.0, schema.FINGER_TRAVEL_M, "[]"), "occupancy_class_weight": (0.0, 1.0, "()"),
           "patch_occupancy_class_weight": (0.0, 1.0, "()")}


@OptimizerConfig.register_subclass("adamw_fused")
@dataclass
class FusedAdamWConfig(AdamWConfig):
    """LeRobot's AdamW with torch's fused kernel (CPU and CUDA): the same update, 2.5 ms a step for our 161
    parameter tensors on one CPU thread instead of 11 ms for torch's per-tensor loop, LeRobot's default there."""

    fused: bool = True


@PreTrainedConfig.register_subclass("peract3d")
@dataclass
class PerAct3DConfig(PreTrainedConfig):
    """Fields group as: observation space, network, objectives, augmentation, optimizer.

    The dataset's `action` column already is the next keyframe, so no delta indices are requested.
    Depth, calibration and actions must reach the policy in physical units: every normalization is IDENTITY.

    Args:
        n_obs_steps: frames per observation; PerAct uses the current one only (must be 1).
        normalization_mapping: LeRobot's per-feature-type normalization; IDENTITY keeps metres and pixels.
        cameras: the cameras to fuse, by the dataset's names; None: every camera the features give RGB, depth
            and calibration for (schema.CAMERAS when the policy is built without features).
        scene_bounds: workspace box (x_min, y_min, z_min, x_max, y_max, z_max), world metres; a 1 m cube as PerAct.
            None: the bounds the dataset records (its action feature's info), schema.WORKSPACE_BOUNDS without one.
        depth_unit: the unit depth maps reach the policy in, "m" or "mm"; None: what LeRobot's reader returns for
            the dataset (its `depth_unit` info and `depth_output_unit`), "m" without a dataset. A batch that
            declares its own unit (schema.DEPTH_SCALE_KEY, as the eval env does) overrides it.
        instructions: the instructions of the dataset the policy was trained on (filled from it; None: unknown).
            An eval env of another world is named by them in the error its other scene bounds raise.
        voxel_size: voxels per axis of the grid (paper: 100, i.e. 1 cm voxels).
        patch_size: voxels per patch edge (paper: 5, so 20^3 = 8000 patches).
        max_depth_m: depth at or beyond this, metres, is no return (sky, far wall) and is never voxelized.
        token_dim: width of patch, proprio and language tokens (PerAct: 64 + 64 proprio).
        num_latents, latent_dim: the Perceiver's latent array (paper: 64 x 64; PerAct: 2048 x 512).
        cross_heads, cross_dim_head: the encoder cross-attention (PerAct: 1 head x 64).
        self_attn_layers, self_heads, self_dim_head: the latent transformer (PerAct: 6 layers, 8 heads x 64).
        decoder_dim_head: width of the single-head patch-query decoder attention.
        decoder_ff_mult: hidden width multiple of the reconstruction feature MLP.
        head_hidden_dim: width of the rotation/gripper/collision MLP.
        input_dropout, attn_dropout: PerAct's 0.1 each.
        rotation_resolution_deg: euler bin width, degrees (PerAct: 5, so 72 bins per axis).
        text_vocab_size, text_max_len: the hashed-word instruction encoder (text.py).
        local_channels: conv channels at the patch grid (5 cm cells).
        local_coarse_channels: conv channels at half that resolution (10 cm cells).
        local_hidden_dim: width of the local feature at a patch (offsets; rotation, gripper, collision).
        local_skip_radius: the offsets see the voxel content of the patches within this many patches.
        local_readout_dim: width of the decoded latents' readout into the U-Net at each patch (None: local_channels).
        inference_patches: select_action computes in-patch offsets at this many most likely patches.
        inference_shifts: select_action runs the network on this many copies of the scene (1, 3 or 5): the
            first as observed, the others shifted by half a patch along every axis (corners of a tetrahedron).
            The translation is the median of the copies' (shifted back), the other heads the argmax of their
            summed log-probabilities. 1: one pass (3: docs/results/inference_shifts.md).
        translation_window_cm: select_action's translation is the probability-weighted mean of the candidate
            voxels within this radius (cm) of the most likely one, per copy; 0: that voxel's centre (PerAct;
            6: docs/results/translation_window.md).
        objective: "policy": the action losses plus `reconstruction`'s, on a dataset with keyframe actions.
            "pretrain": `reconstruction`'s losses alone ("full" or "masked"), on any RGB-D dataset with calibration,
            unlabeled ones included; the action heads are not run and learn nothing, so such a checkpoint refuses
            `select_action` until it is fine-tuned with --policy.path=<it> --policy.objective=policy.
        reconstruction: "none" (PerAct), "full" or "masked" (the paper's rows).
        mask_ratio: fraction of patches hidden on a masked sample (paper: 0.8).
        mask_sample_fraction: fraction of a batch's samples that are masked (paper: 0.5).
        mask_scope: what a masked sample hides, and from what. "input" (the paper): the patches are hidden
            from the whole network and every loss applies. "encoder": hidden from the encoder only (the latents
            must still reconstruct them) while the local decoder sees every occupied patch, so the action is
            never trained on a scene whose handle is hidden. "reconstruction": as "input", but a masked
            sample trains the reconstruction only; the action losses average over the unmasked samples.
        patch_occupancy_class_weight, occupancy_class_weight: eq. 1's class-imbalance w (weight on occupied, 1 - w
            on empty) at the two levels of the factorized occupancy p(voxel) = p(patch) p(voxel | patch); the
            defaults are the empty fractions measured on RLBench open-drawer (losses.suggest_occupancy_weights
            measures them on your data).
        *_loss_weight: weights of the six loss terms (PerAct and the paper: 1 each).
        augment: PerAct's SE(3) augmentation in training.
        aug_translation_m: translation range per axis, metres (PerAct: 0.125).
        aug_yaw_deg, aug_yaw_step_deg: yaw range and step, degrees (PerAct: +-45 in 5-degree steps).
        aug_max_tries: draws before a sample is left unaugmented (PerAct resamples when the target leaves the grid).
        aug_color_prob: probability a training sample is recoloured (0: off, PerAct's recipe); needs `augment`.
            0.5 was chosen on the validation seeds (docs/experiments.md).
        aug_color_cell_m: edge of the world-aligned cells that each get their own colour transform, metres
            (<= 0: one transform per sample); with aug_color_cell_min_m, the largest edge.
        aug_color_cell_min_m: > 0: each recoloured sample draws its cell edge from U(aug_color_cell_min_m,
            aug_color_cell_m), so parts of any size between change as one (0: every cell aug_color_cell_m).
        aug_color_mode: a cell's transform: "gain_shift" (per-channel gain and shift about its own colour) or
            "recolor" (its mean colour moved to one drawn uniformly from the RGB cube, the colours about the mean
            scaled by the gain; aug_color_shift unused). recolor with cells of 5-40 cm was chosen on the validation
            seeds over gain_shift in 10 cm cells (docs/results/seed_robustness_recolor.md).
        aug_color_gain, aug_color_shift: per-channel gain U(1 +- gain) and shift U(+-shift), in [0, 1] colour
            units; the defaults take mid-grey anywhere from black to white.
        aug_finger_m: a closed gripper's finger positions in the proprio move apart or together by
            U(+-aug_finger_m) metres per sample (0: off, PerAct's recipe); needs `augment`. Where closed fingers
            stop is the held bar's size, which the demos show for one bar only (0.01: docs/results/finger_width.md).
        optimizer_lr, optimizer_weight_decay, optimizer_betas: AdamW (PerAct: LAMB, lr 5e-4, weight decay 1e-6).
        scheduler_warmup_steps, scheduler_decay_steps, scheduler_decay_lr: linear warm-up, then cosine decay
            (LeRobot's cosine_decay_with_warmup, which scales both down when training is shorter; warm-up 0 =
            constant lr as PerAct).
    """

    n_obs_steps: int = 1
    normalization_mapping: dict[str, NormalizationMode] = field(default_factory=lambda: {
        "VISUAL": NormalizationMode.IDENTITY,
        "STATE": NormalizationMode.IDENTITY,
        "ACTION": NormalizationMode.IDENTITY,
    })
    push_to_hub: bool = False

    # observation space
    cameras: list[str] | None = None
    scene_bounds: list[float] | None = None
    depth_unit: str | None = None
    instructions: list[str] | None = None
    voxel_size: int = 100
    patch_size: int = 5
    max_depth_m: float = schema.MAX_DEPTH_M

    # network
    token_dim: int = 64
    num_latents: int = 64
    latent_dim: int = 64
    cross_heads: int = 1
    cross_dim_head: int = 64
    self_attn_layers: int = 6
    self_heads: int = 8
    self_dim_head: int = 64
    decoder_dim_head: int = 32
    decoder_ff_mult: int = 2
    head_hidden_dim: int = 256
    input_dropout: float = 0.1
    attn_dropout: float = 0.1
    rotation_resolution_deg: float = 5.0
    text_vocab_size: int = 4096
    text_max_len: int = 16
    local_channels: int = 16
    local_coarse_channels: int = 32
    local_hidden_dim: int = 64
    local_skip_radius: int = 2
    local_readout_dim: int | None = None
    inference_patches: int = 8
    inference_shifts: int = 3
    translation_window_cm: float = 6.0

    # objectives
    objective: str = "policy"
    reconstruction: str = "masked"
    mask_ratio: float = 0.8
    mask_sample_fraction: float = 0.5
    mask_scope: str = "encoder"
    patch_occupancy_class_weight: float = 0.89
    occupancy_class_weight: float = 0.85
    translation_loss_weight: float = 1.0
    rotation_loss_weight: float = 1.0
    gripper_loss_weight: float = 1.0
    collision_loss_weight: float = 1.0
    occupancy_loss_weight: float = 1.0
    rgb_loss_weight: float = 1.0

    # augmentation (training only)
    augment: bool = True
    aug_translation_m: float = 0.125
    aug_yaw_deg: float = 45.0
    aug_yaw_step_deg: float = 5.0
    aug_max_tries: int = 10
    aug_color_prob: float = 0.5
    aug_color_cell_m: float = 0.4
    aug_color_gain: float = 0.5
    aug_color_shift: float = 0.25
    aug_color_cell_min_m: float = 0.05
    aug_color_mode: str = "recolor"
    aug_finger_m: float = 0.01

    optimizer_lr: float = 1e-3
    optimizer_weight_decay: float = 1e-6
    optimizer_betas: tuple[float, float] = (0.9, 0.999)
    scheduler_warmup_steps: int = 100
    scheduler_decay_steps: int = 2500
    scheduler_decay_lr: float = 5e-5

    def __post_init__(self):
        super().__post_init__()
        for name, choices in _CHOICES.items():
            if getattr(self, name) not in choices:
                raise ValueError(f"{name} must be one of {choices}; got {getattr(self, name)!r}")
        for name, (lo, hi, ends) in _RANGES.items():
            value = getattr(self, name)
            if value is not None and not _within(value, lo, hi, ends):
                raise ValueError(f"{name} must be in {ends[0]}{lo}, {hi}{ends[1]}; got {value}")
        if self.objective == "pretrain" and self.reconstruction == "none":
            raise ValueError('objective="pretrain" trains the reconstruction alone: set reconstruction to "masked" '
                             'or "full"')
        if self.aug_color_cell_min_m > 0 and not self.aug_color_cell_min_m <= self.aug_color_cell_m:
            raise ValueError(f"aug_color_cell_min_m {self.aug_color_cell_min_m} needs aug_color_cell_m >= it (the "
                             f"largest cell edge); got aug_color_cell_m {self.aug_color_cell_m}")
        if self.voxel_size % self.patch_size:
            raise ValueError(f"voxel_size {self.voxel_size} must be a multiple of patch_size {self.patch_size}")
        if self.scene_bounds is not None:
            schema.check_scene_bounds(self.scene_bounds, "scene_bounds")
        if self.cameras is not None and not self.cameras:
            raise ValueError("cameras is empty: name at least one camera, or leave it None to fuse every camera")

    def get_optimizer_preset(self) -> AdamWConfig:
        return FusedAdamWConfig(lr=self.optimizer_lr, weight_decay=self.optimizer_weight_decay,
                                betas=tuple(self.optimizer_betas))

    def get_scheduler_preset(self) -> CosineDecayWithWarmupSchedulerConfig | None:
        if self.scheduler_warmup_steps <= 0:
            return None
        return CosineDecayWithWarmupSchedulerConfig(
            num_warmup_steps=self.scheduler_warmup_steps, num_decay_steps=self.scheduler_decay_steps,
            peak_lr=self.optimizer_lr, decay_lr=self.scheduler_decay_lr)

    def required_input_keys(self) -> list[str]:
        """Every observation key the policy reads, in a stable order (cameras must be resolved)."""
        keys = []
        for cam in self.resolved_cameras():
            keys += [schema.rgb_key(cam), schema.depth_key(cam), schema.intrinsics_key(cam), schema.extrinsics_key(cam)]
        return keys + [schema.STATE_KEY]

    def resolved_cameras(self) -> list[str]:
        if self.cameras is None:
            raise ValueError("cameras are not resolved yet: build the policy with the dataset's features, or set "
                             "cameras")
        return list(self.cameras)

    def validate_features(self) -> None:
        """LeRobot's hook: the dataset contract checks the features and picks the cameras
        (dataset_contract.check_features)."""
        from lerobot_peract3d.dataset_contract import check_features

        check_features(self)

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> None:
        return None

    @property
    def reward_delta_indices(self) -> None:
        return None


def _within(value, lo, hi, ends: str) -> bool:
    """lo <= value <= hi, each end closed ("[", "]") or open ("(", ")")."""
    above = lo <= value if ends[0] == "[" else lo < value
    below = value <= hi if ends[1] == "]" else value < hi
    return above and below
