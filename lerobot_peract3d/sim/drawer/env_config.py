"""`--env.type=robosuite_drawer`: LeRobot's config for the drawer world's keyframe env, and its gym ids.

Import-cheap on purpose (no robosuite): the gym entry point is a string, resolved only when an env is made.
"""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.envs.configs import EnvConfig

from lerobot_peract3d import schema
from lerobot_peract3d.sim.env_config import RGBDEnvConfig, register_gym_ids

GYM_NAMESPACE = "gym_robosuite_drawer"
ENTRY_POINT = "lerobot_peract3d.sim.drawer.env:DrawerKeyframeEnv"


@EnvConfig.register_subclass("robosuite_drawer")
@dataclass
class RobosuiteDrawerEnv(RGBDEnvConfig):
    """`task` is the test condition (schema.CONDITIONS); the drawer is drawn per episode unless given."""

    task: str | None = "open_drawer"
    drawer: str = "random"
    episode_length: int = schema.MAX_KEYFRAMES  # in keyframes
    # episode seed = seed_offset + lerobot-eval's seed + i: the default keeps eval seeds apart from recorded ones;
    # 0 replays the recording seeds (the training episodes), which is how the benchmark picks its checkpoint
    seed_offset: int = schema.EVAL_SEED_OFFSET

    def __post_init__(self):
        if self.task not in schema.CONDITIONS:
            raise ValueError(f"--env.task={self.task!r} is not a condition; expected one of {schema.CONDITIONS}")
        schema.check_drawer(self.drawer, "--env.drawer")

    @property
    def gym_kwargs(self) -> dict:
        return {"drawer": self.drawer, "max_keyframes": self.episode_length, "seed_offset": self.seed_offset,
                "max_episode_steps": self.episode_length}


register_gym_ids(GYM_NAMESPACE, ENTRY_POINT, schema.CONDITIONS, "condition")
