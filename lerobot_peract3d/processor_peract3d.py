"""Pre/post-processing pipelines for peract3d, from LeRobot's own steps (saved and loaded with checkpoints).

pre:  rename -> add batch dim -> device -> normalizer (IDENTITY for every feature type)
post: unnormalizer (IDENTITY) -> cpu
Nothing rescales here on purpose: RGB stays in [0, 1] (the policy maps it to [-1, 1] as PerAct does), depth
stays in metres and calibration stays exact. The (un)normalizer steps are kept so that a user who changes
config.normalization_mapping gets the standard behaviour, and so checkpoints have LeRobot's usual layout.
"""

from __future__ import annotations

from typing import Any

import torch

from lerobot.processor import PolicyAction, PolicyProcessorPipeline
from lerobot.processor.factory import make_default_policy_processor_steps, make_policy_processor_pipelines

from lerobot_peract3d.configuration_peract3d import PerAct3DConfig


def make_peract3d_pre_post_processors(
    config: PerAct3DConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
    dataset_meta: Any | None = None,
) -> tuple[PolicyProcessorPipeline[dict[str, Any], dict[str, Any]], PolicyProcessorPipeline[PolicyAction, PolicyAction]]:
    s = make_default_policy_processor_steps(config, dataset_stats)
    return make_policy_processor_pipelines(
        input_steps=[s.rename_observations, s.add_batch_dim, s.to_device, s.normalize],
        output_steps=[s.unnormalize, s.to_cpu],
    )
