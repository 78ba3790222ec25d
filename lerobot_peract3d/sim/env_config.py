"""What every world's LeRobot env config shares: the RGB-D observation features, their map to the dataset's keys,
the env processor that lays depth out as the dataset does, and the gym ids.

Import-cheap on purpose (no robosuite): the plugin's discovery module imports the worlds' configs, and a gym
entry point is a string, resolved only when an env is made.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gymnasium as gym
import torch
from lerobot.configs import FeatureType, PipelineFeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.processor import ObservationProcessorStep, PolicyProcessorPipeline, ProcessorStepRegistry

from lerobot_peract3d import schema


def register_gym_ids(namespace: str, entry_point: str, tasks, task_kwarg: str) -> None:
    """`<namespace>/<task>` for every task, made by `entry_point` with `task_kwarg=task` (LeRobot makes
    `gym_<env type>/<task>`)."""
    for task in tasks:
        gym_id = f"{namespace}/{task}"
        if gym_id not in gym.registry:
            gym.register(id=gym_id, entry_point=entry_point, kwargs={task_kwarg: task})


def rgbd_env_features(cameras, image_size: tuple[int, int]) -> dict[str, PolicyFeature]:
    """The keyframe env's features (`sim.keyframe_env.observation_space`), as LeRobot's EnvConfig declares them."""
    h, w = image_size
    feats = {schema.ACTION_KEY: PolicyFeature(type=FeatureType.ACTION, shape=(schema.ACTION_DIM,)),
             "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(schema.STATE_DIM,))}
    for cam in cameras:
        feats[f"pixels/{cam}"] = PolicyFeature(type=FeatureType.VISUAL, shape=(h, w, 3))
        feats[schema.env_obs_key(schema.depth_key(cam))] = PolicyFeature(type=FeatureType.VISUAL, shape=(h, w, 1))
        feats[schema.env_obs_key(schema.intrinsics_key(cam))] = PolicyFeature(type=FeatureType.STATE, shape=(9,))
        feats[schema.env_obs_key(schema.extrinsics_key(cam))] = PolicyFeature(type=FeatureType.STATE, shape=(16,))
    return feats


def rgbd_features_map(cameras) -> dict[str, str]:
    """Env feature -> the dataset's feature key."""
    fmap = {schema.ACTION_KEY: schema.ACTION_KEY, "agent_pos": schema.STATE_KEY}
    for cam in cameras:
        fmap[f"pixels/{cam}"] = schema.rgb_key(cam)
        for key in (schema.depth_key(cam), schema.intrinsics_key(cam), schema.extrinsics_key(cam)):
            fmap[schema.env_obs_key(key)] = key
    return fmap


def _depth_keys(keys) -> list[str]:
    prefix = schema.rgb_key("")
    return [k for k in keys if k.startswith(prefix) and k.endswith("_depth")]


@ProcessorStepRegistry.register("peract3d_depth_channel_first")
@dataclass
class DepthChannelFirstStep(ObservationProcessorStep):
    """The env's depth maps (B, H, W, 1), as gym images are laid out, -> (B, 1, H, W), the dataset's layout: LeRobot's
    preprocess_observation makes `pixels` channel-first but passes other arrays through as they are. With this
    step the policy reads one layout, from the dataset and the env alike. It also declares the env's depth unit
    (metres) in the batch, so a policy trained on depth read in millimetres reads the env's right."""

    def observation(self, observation: dict) -> dict:
        out = dict(observation)
        for key in _depth_keys(observation):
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
        for key in _depth_keys(obs):
            if len(obs[key].shape) == 3:
                h, w, c = obs[key].shape
                obs[key] = PolicyFeature(type=obs[key].type, shape=(c, h, w))
        return {**features, PipelineFeatureType.OBSERVATION: obs}


def rgbd_env_processors():
    """lerobot-eval runs these around the policy's own processors: depth channel-first before them."""
    return PolicyProcessorPipeline(steps=[DepthChannelFirstStep()]), PolicyProcessorPipeline(steps=[])


@dataclass
class RGBDEnvConfig(EnvConfig):
    """What every world's `--env.type` shares: the project's cameras as RGB-D observation features mapped to the
    dataset's keys, a video frame per keyframe, and the depth processor. Each world's config adds its tasks,
    episodes and gym kwargs."""

    fps: int = 2  # keyframes per second of video, not the control rate
    features: dict[str, PolicyFeature] = field(
        default_factory=lambda: rgbd_env_features(schema.CAMERAS, (schema.IMAGE_HEIGHT, schema.IMAGE_WIDTH)))
    features_map: dict[str, str] = field(default_factory=lambda: rgbd_features_map(schema.CAMERAS))

    def get_env_processors(self):
        return rgbd_env_processors()
