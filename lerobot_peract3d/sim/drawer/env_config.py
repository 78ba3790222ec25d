"""`--env.type=robosuite_drawer`: LeRobot's config for the keyframe env, and its gym ids.

Import-cheap on purpose (no robosuite): the gym entry point is a string, resolved only when an env is made.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gymnasium as gym
import torch
from lerobot.configs import FeatureType, PipelineFeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.processor import (
    ObservationProcessorStep,
    PolicyProcessorPipeline,
    ProcessorStepRegistry,
)

from lerobot_peract3d import schema

GYM_NAMESPACE = "gym_robosuite_drawer"
ENTRY_POINT = "lerobot_peract3d.sim.keyframe_env:DrawerKeyframeEnv"


def _register_gym_ids() -> None:
    for condition in schema.CONDITIONS:
        gym_id = f"{GYM_NAMESPACE}/{condition}"
        if gym_id not in gym.registry:
            gym.register(id=gym_id, entry_point=ENTRY_POINT, kwargs={"condition": condition})


def _features() -> dict[str, PolicyFeature]:
    h, w = schema.IMAGE_HEIGHT, schema.IMAGE_WIDTH
    feats = {schema.ACTION_KEY: PolicyFeature(type=FeatureType.ACTION, shape=(schema.ACTION_DIM,)),
             "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(schema.STATE_DIM,))}
    for cam in schema.CAMERAS:
        feats[f"pixels/{cam}"] = PolicyFeature(type=FeatureType.VISUAL, shape=(h, w, 3))
        feats[schema.env_obs_key(schema.depth_key(cam))] = PolicyFeature(type=FeatureType.VISUAL, shape=(h, w, 1))
        feats[schema.env_obs_key(schema.intrinsics_key(cam))] = PolicyFeature(type=FeatureType.STATE, shape=(9,))
        feats[schema.env_obs_key(schema.extrinsics_key(cam))] = PolicyFeature(type=FeatureType.STATE, shape=(16,))
    return feats


def _features_map() -> dict[str, str]:
    fmap = {schema.ACTION_KEY: schema.ACTION_KEY, "agent_pos": schema.STATE_KEY}
    for cam in schema.CAMERAS:
        fmap[f"pixels/{cam}"] = schema.rgb_key(cam)
        for key in (schema.depth_key(cam), schema.intrinsics_key(cam), schema.extrinsics_key(cam)):
            fmap[schema.env_obs_key(key)] = key
    return fmap


@ProcessorStepRegistry.register("peract3d_depth_channel_first")
@dataclass
class DepthChannelFirstStep(ObservationProcessorStep):
    """The env's depth maps (B, H, W, 1), as gym images are laid out, -> (B, 1, H, W), the dataset's layout: LeRobot's
    preprocess_observation makes `pixels` channel-first but passes other arrays through as they are. With this
    step the policy reads one layout, from the dataset and the env alike. It also declares the env's depth unit
    (metres) in the batch, so a policy trained on depth read in millimetres reads the env's right."""

    def observation(self, observation: dict) -> dict:
        out = dict(observation)
        for cam in schema.CAMERAS:
            key = schema.depth_key(cam)
            if key not in out:
                continue
            d = torch.as_tensor(out[key])
            if d.dim() == 3:  # one unbatched env
                d = d[None]
            if d.dim() != 4 or d.shape[-1] != 1:
                raise ValueError(f"{key} from the env must be (B, H, W, 1) metres; got shape {tuple(d.shape)}")
            out[key] = d.permute(0, 3, 1, 2).contiguous()  # (B, 1, H, W)
            out[schema.DEPTH_SCALE_KEY] = torch.ones(d.shape[0], 1)  # metres per unit
        return out

    def transform_features(self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
                           ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        obs = dict(features.get(PipelineFeatureType.OBSERVATION, {}))
        for cam in schema.CAMERAS:
            key = schema.depth_key(cam)
            if key in obs and len(obs[key].shape) == 3:
                h, w, c = obs[key].shape
                obs[key] = PolicyFeature(type=obs[key].type, shape=(c, h, w))
        return {**features, PipelineFeatureType.OBSERVATION: obs}


@EnvConfig.register_subclass("robosuite_drawer")
@dataclass
class RobosuiteDrawerEnv(EnvConfig):
    """`task` is the test condition (schema.CONDITIONS); the drawer is drawn per episode unless given."""

    task: str | None = "open_drawer"
    fps: int = 2  # keyframes per second of video, not the control rate
    drawer: str = "random"
    episode_length: int = schema.MAX_KEYFRAMES  # in keyframes
    # episode seed = seed_offset + lerobot-eval's seed + i: the default keeps eval seeds apart from recorded ones;
    # 0 replays the recording seeds (the training episodes), which is how the benchmark picks its checkpoint
    seed_offset: int = schema.EVAL_SEED_OFFSET
    features: dict[str, PolicyFeature] = field(default_factory=_features)
    features_map: dict[str, str] = field(default_factory=_features_map)

    def __post_init__(self):
        if self.task not in schema.CONDITIONS:
            raise ValueError(f"--env.task={self.task!r} is not a condition; expected one of {schema.CONDITIONS}")
        schema.check_drawer(self.drawer, "--env.drawer")

    def get_env_processors(self):
        """lerobot-eval runs these around the policy's own processors: depth channel-first before them."""
        return PolicyProcessorPipeline(steps=[DepthChannelFirstStep()]), PolicyProcessorPipeline(steps=[])

    @property
    def gym_kwargs(self) -> dict:
        return {"drawer": self.drawer, "max_keyframes": self.episode_length, "seed_offset": self.seed_offset,
                "max_episode_steps": self.episode_length}


_register_gym_ids()
