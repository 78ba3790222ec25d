"""The drawer world's keyframe env (`--env.type=robosuite_drawer`): one drawer to open in one Table I condition."""

from __future__ import annotations

from lerobot_peract3d import schema
from lerobot_peract3d.sim.drawer.world import CabinetWorld, draw_episode
from lerobot_peract3d.sim.keyframe_env import KeyframeEnv

RENDER_CAMERA = "left_shoulder"


class DrawerKeyframeEnv(KeyframeEnv):
    """Episode i draws its cabinet from seed `seed_offset + seed` (reset's seed), or the seed after the last."""

    def __init__(self, condition: str = "open_drawer", drawer: str = "random", max_keyframes: int = schema.MAX_KEYFRAMES,
                 seed_offset: int = schema.EVAL_SEED_OFFSET, render_mode: str = "rgb_array", render_size: int = 256):
        draw_episode(0, condition, drawer)  # validates the names before any MuJoCo work
        super().__init__(CabinetWorld, schema.CAMERAS, (schema.IMAGE_HEIGHT, schema.IMAGE_WIDTH),
                         schema.WORKSPACE_BOUNDS, max_keyframes, RENDER_CAMERA, render_mode, render_size)
        self.condition, self.drawer, self.seed_offset = condition, drawer, seed_offset
        self._next_seed = seed_offset

    def draw_episode(self, seed: int | None):
        episode_seed = self.seed_offset + seed if seed is not None else self._next_seed
        self._next_seed = episode_seed + 1
        episode = draw_episode(episode_seed, self.condition, self.drawer)
        return episode, {"episode_seed": episode_seed, "drawer": episode.drawer}

    def step_info(self) -> dict:
        return {"opening": self.world.drawer_opening(self.world.episode.drawer)}
