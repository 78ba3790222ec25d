"""The LIBERO world's keyframe env (`--env.type=libero_rgbd`): one task of a suite, in the benchmark's protocol.

Episodes start from the benchmark's fixed initial states in order (episode i of an env: state
`first_init_state + i`), or with `init_states=False` from fresh placements drawn from seeds (validation: never the
benchmark's states). After LIBERO's 10 settling steps the policy acts keyframe by keyframe through the motion
primitives; LIBERO's `_check_success` is read after every control step, and the episode ends at the first
success. Control steps count against the suite's limit (300 for LIBERO-Goal): `is_success`, what lerobot-eval
reports, is a success within the limit. An episode goes on past the limit, up to `max_keyframes` or twice the
limit, so that a late success is seen and logged (`success_step`, and the per-episode log of `episode_log`).
"""

from __future__ import annotations

import json
from pathlib import Path

from lerobot_peract3d import schema
from lerobot_peract3d.sim.keyframe_env import KeyframeEnv, execute_keyframe
from lerobot_peract3d.sim.libero.world import MAX_CONTROL_STEPS, SCENE_BOUNDS, LiberoEpisode

RENDER_CAMERA = "front"
MAX_KEYFRAMES = 20  # the experts' demos take 4-11 keyframes; the control-step limit is what ends most episodes
OVERRUN = 2  # an episode is cut at this many times the suite's control-step limit


class TaskDone(Exception):
    """Raised between control steps when the task succeeded: the episode ends there."""


class StepsExhausted(Exception):
    """Raised between control steps when the episode's hard cap is reached."""


class LiberoKeyframeEnv(KeyframeEnv):
    """One task of a LIBERO suite; `reset` places the next episode (see the module docstring)."""

    def __init__(self, suite: str = "libero_goal", task: str | int = 0, init_states: bool = True,
                 first_init_state: int = 0, seed_offset: int = schema.EVAL_SEED_OFFSET,
                 max_keyframes: int = MAX_KEYFRAMES, max_control_steps: int | None = None,
                 episode_log: str | None = None, render_mode: str = "rgb_array", render_size: int = 256):
        from lerobot_peract3d.sim.libero.world import LiberoWorld

        limit = max_control_steps or MAX_CONTROL_STEPS.get(suite)
        if limit is None or limit < 1:
            raise ValueError(f"suite {suite!r} has no control-step limit this code knows ({MAX_CONTROL_STEPS}): "
                             f"pass max_control_steps")
        self._world = LiberoWorld(suite)  # builds no env yet: the task is checked against the suite's names
        self.task = self._world.suite.task_index(task) if isinstance(task, str) else task
        self._world.suite.check_task(self.task)
        super().__init__(lambda episode: self._world, self._world.cameras, self._world.image_size, SCENE_BOUNDS,
                         max_keyframes, RENDER_CAMERA, render_mode, render_size)
        self.suite_name, self.use_init_states = suite, init_states
        self.first_init_state, self.seed_offset = first_init_state, seed_offset
        self.control_step_limit = limit
        self.episode_log = Path(episode_log) if episode_log else None
        self._episodes = 0
        self._success_step: int | None = None

    def draw_episode(self, seed: int | None):
        if self.use_init_states:
            index = self.first_init_state + self._episodes
            episode = LiberoEpisode(task=self.task, init_state=index)
            info = {"init_state": index}
        else:
            episode_seed = self.seed_offset + (seed if seed is not None else self._episodes)
            episode = LiberoEpisode(task=self.task, seed=episode_seed)
            info = {"episode_seed": episode_seed}
        self._episodes += 1
        self._success_step = None
        return episode, info

    def act(self, action) -> bool:
        world = self.world
        if self._success_step is not None:  # the episode ended at its success
            return True

        def watch(command) -> None:  # before each control step: the state the previous one left
            if world.success():
                raise TaskDone
            if world.control_steps >= OVERRUN * self.control_step_limit:
                raise StepsExhausted

        try:
            self._gripper_open = execute_keyframe(world, action, self._gripper_open, on_step=watch)
        except (TaskDone, StepsExhausted):
            pass
        if self._success_step is None and world.success():
            self._success_step = world.control_steps
        return self._success_step is not None and self._success_step <= self.control_step_limit

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        out_of_steps = self.world.control_steps >= OVERRUN * self.control_step_limit
        ended = self._success_step is not None or out_of_steps or truncated
        terminated = terminated or self._success_step is not None
        truncated = ended and not terminated
        if ended:
            self._log_episode()
        return obs, reward, terminated, truncated, info

    def step_info(self) -> dict:
        late = self._success_step is not None and self._success_step > self.control_step_limit
        return {"control_steps": self.world.control_steps, "success_step": self._success_step,
                "success_after_limit": late}

    def _log_episode(self) -> None:
        if self.episode_log is None:
            return
        episode = self.world.episode
        record = {"suite": self.suite_name, "task": self.task, "task_name": self.world.task_name,
                  "init_state": episode.init_state, "seed": episode.seed, "keyframes": self._steps,
                  "limit": self.control_step_limit, **self.step_info()}
        record["success"] = record["success_step"] is not None and not record["success_after_limit"]
        self.episode_log.parent.mkdir(parents=True, exist_ok=True)
        with open(self.episode_log, "a") as f:
            f.write(json.dumps(record) + "\n")
