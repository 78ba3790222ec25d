"""The policy's action space over any world: a Gymnasium env whose step is one keyframe, for `lerobot-eval`.

An action is `[x, y, z, qx, qy, qz, qw, gripper_open, ignore_collision]`: an absolute world-frame grip-site
pose. The arm reaches it through the OSC controller along a straight, slerped path (`motion.move_to`), then
the gripper is set, then the cameras render the next observation. A world's env (sim/drawer/env.py,
sim/libero/env.py) says how an episode is drawn from a seed and how many keyframes and control steps it may take.

Input handling (documented, never a crash inside MuJoCo): a non-finite action or a quaternion whose norm is
off 1 by more than `schema.QUAT_NORM_TOLERANCE` raises ValueError; other quaternions are normalized; positions
outside the world's scene bounds are clamped to them; gripper_open and ignore_collision are thresholded at 0.5; of
a grasp and its half-turn mirror about the approach axis (the same grasp for the parallel gripper), the nearer is
reached. ignore_collision is accepted for PerAct compatibility: the straight-line path does not plan around
obstacles, so it has no effect.
"""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym
import numpy as np
from scipy.spatial.transform import Rotation

from lerobot_peract3d import schema
from lerobot_peract3d.gripper_symmetry import nearest_mirror
from lerobot_peract3d.sim.motion import GRIPPER_CLOSE, GRIPPER_OPEN, StepHook, move_to, set_gripper
from lerobot_peract3d.sim.world import World, state_vector


def check_action(action, bounds) -> tuple[np.ndarray, Rotation, bool]:
    """Validate a keyframe action; returns the position clamped to `bounds`, the rotation and gripper_open."""
    a = np.asarray(action, dtype=float).reshape(-1)
    if a.shape != (schema.ACTION_DIM,):
        raise ValueError(f"keyframe action must have {schema.ACTION_DIM} values {schema.ACTION_NAMES}, got shape {np.shape(action)}")
    if not np.all(np.isfinite(a)):
        bad = [n for n, v in zip(schema.ACTION_NAMES, a) if not np.isfinite(v)]
        raise ValueError(f"keyframe action has non-finite values in {bad}")
    quat = a[3:7]
    norm = float(np.linalg.norm(quat))
    if abs(norm - 1.0) > schema.QUAT_NORM_TOLERANCE:
        raise ValueError(f"keyframe action quaternion (qx, qy, qz, qw)={quat.tolist()} has norm {norm:.3g}; expected "
                         f"1 +- {schema.QUAT_NORM_TOLERANCE}")
    lo, hi = np.array(bounds[:3]), np.array(bounds[3:])
    return np.clip(a[:3], lo, hi), Rotation.from_quat(quat / norm), bool(a[7] >= 0.5)


def execute_keyframe(world: World, action, gripper_open: bool, on_step: StepHook | None = None) -> bool:
    """Move to the keyframe's pose with the gripper as it is, then set the gripper. Returns the new state."""
    pos, rot, want_open = check_action(action, world.scene_bounds)
    rot = nearest_mirror(rot, world.grip_pose()[1])  # the same grasp, by the shorter wrist turn
    move_to(world, pos, rot, GRIPPER_OPEN if gripper_open else GRIPPER_CLOSE, on_step)
    if want_open != gripper_open:
        set_gripper(world, GRIPPER_OPEN if want_open else GRIPPER_CLOSE, on_step)
    return want_open


def observation_space(cameras, image_size: tuple[int, int]) -> gym.spaces.Dict:
    """The env's observation: RGB under `pixels`, depth and calibration under their own top-level keys (as
    LeRobot's preprocess_observation turns them into the dataset's feature keys), the state as `agent_pos`, and
    the world's scene bounds (a policy of another world refuses them)."""
    h, w = image_size
    spaces = {
        "pixels": gym.spaces.Dict({cam: gym.spaces.Box(0, 255, (h, w, 3), np.uint8) for cam in cameras}),
        "agent_pos": gym.spaces.Box(-np.inf, np.inf, (schema.STATE_DIM,), np.float32),
        schema.env_obs_key(schema.SCENE_BOUNDS_KEY): gym.spaces.Box(-np.inf, np.inf, (6,), np.float32),
    }
    for cam in cameras:
        spaces[schema.env_obs_key(schema.depth_key(cam))] = gym.spaces.Box(0, np.inf, (h, w, 1), np.float32)
        spaces[schema.env_obs_key(schema.intrinsics_key(cam))] = gym.spaces.Box(-np.inf, np.inf, (9,), np.float32)
        spaces[schema.env_obs_key(schema.extrinsics_key(cam))] = gym.spaces.Box(-np.inf, np.inf, (16,), np.float32)
    return gym.spaces.Dict(spaces)


def action_space(bounds) -> gym.spaces.Box:
    lo = np.array(list(bounds[:3]) + [-1] * 4 + [0, 0], np.float32)
    hi = np.array(list(bounds[3:]) + [1] * 4 + [1, 1], np.float32)
    return gym.spaces.Box(lo, hi, dtype=np.float32)


class KeyframeEnv(gym.Env):
    """One episode of a world, at most `max_keyframes` actions. A world's env gives `make_world(first_episode)`
    and `draw_episode(seed)`; `task_description` is the world's instruction."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 2}

    def __init__(self, make_world: Callable[[object], World], cameras, image_size: tuple[int, int], scene_bounds,
                 max_keyframes: int, render_camera: str, render_mode: str = "rgb_array", render_size: int = 256):
        if max_keyframes < 1:
            raise ValueError(f"max_keyframes must be at least 1 (actions per episode); got {max_keyframes}")
        self._make_world = make_world
        self.max_keyframes = max_keyframes
        self.render_camera, self.render_mode, self.render_size = render_camera, render_mode, render_size
        self.observation_space = observation_space(cameras, image_size)
        self.action_space = action_space(scene_bounds)
        self.world: World | None = None
        self._gripper_open = True
        self._steps = 0

    def draw_episode(self, seed: int | None) -> tuple[object, dict]:
        """The next episode (seed None: the one after the last) and what reset's info says about it."""
        raise NotImplementedError

    @property
    def task_description(self) -> str:
        return self.world.instruction if self.world else ""

    def _observation(self) -> dict:
        frames = self.world.render_frames()
        obs = {"pixels": {cam: f.rgb for cam, f in frames.items()},
               "agent_pos": state_vector(self.world, float(self._gripper_open), self._steps),
               schema.env_obs_key(schema.SCENE_BOUNDS_KEY): np.asarray(self.world.scene_bounds, np.float32)}
        for cam, f in frames.items():
            obs[schema.env_obs_key(schema.depth_key(cam))] = f.depth
            obs[schema.env_obs_key(schema.intrinsics_key(cam))] = f.intrinsics.reshape(9)
            obs[schema.env_obs_key(schema.extrinsics_key(cam))] = f.extrinsics.reshape(16)
        return obs

    def reset(self, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        episode, info = self.draw_episode(seed)
        if self.world is None:
            self.world = self._make_world(episode)
        self.world.reset_episode(episode)
        self._gripper_open, self._steps = True, 0
        return self._observation(), {"task": self.task_description, "is_success": False, **info}

    def act(self, action) -> bool:
        """Execute one keyframe action; returns the episode's success after it."""
        self._gripper_open = execute_keyframe(self.world, action, self._gripper_open)
        return self.world.success()

    def step(self, action):
        if self.world is None:
            raise RuntimeError("call reset() before step()")
        success = self.act(action)
        self._steps += 1
        truncated = self._steps >= self.max_keyframes and not success
        info = {"is_success": success, "task": self.task_description, **self.step_info()}
        return self._observation(), float(success), success, truncated, info

    def step_info(self) -> dict:
        """What a world's env adds to step's info."""
        return {}

    def render(self):
        s = self.render_size
        return self.world.render_frames((self.render_camera,), (s, s))[self.render_camera].rgb

    def close(self):
        if self.world is not None:
            self.world.close()
            self.world = None
