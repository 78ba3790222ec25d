"""The policy's action space: a Gymnasium env whose step is one keyframe, for `lerobot-eval`.

An action is `[x, y, z, qx, qy, qz, qw, gripper_open, ignore_collision]`: an absolute world-frame grip-site
pose. The arm reaches it through the OSC controller along a straight, slerped path (`motion.move_to`), then
the gripper is set, then the cameras render the next observation.

Input handling (documented, never a crash inside MuJoCo): a non-finite action or a quaternion whose norm is
off 1 by more than `schema.QUAT_NORM_TOLERANCE` raises ValueError; other quaternions are normalized; positions outside the workspace
bounds are clamped to them; gripper_open and ignore_collision are thresholded at 0.5; of a grasp and its
half-turn mirror about the approach axis (the same grasp for the parallel gripper), the nearer is reached. ignore_collision is
accepted for PerAct compatibility: the straight-line path does not plan around obstacles, so it has no effect.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from scipy.spatial.transform import Rotation

from lerobot_peract3d import schema
from lerobot_peract3d.gripper_symmetry import nearest_mirror
from lerobot_peract3d.sim.cameras import render_cameras
from lerobot_peract3d.sim.motion import GRIPPER_CLOSE, GRIPPER_OPEN, move_to, set_gripper
from lerobot_peract3d.sim.world import CabinetWorld, draw_episode

RENDER_CAMERA = "left_shoulder"


def check_action(action) -> tuple[np.ndarray, Rotation, bool]:
    """Validate a keyframe action; returns the (clamped) position, the rotation and gripper_open."""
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
    lo, hi = np.array(schema.WORKSPACE_BOUNDS[:3]), np.array(schema.WORKSPACE_BOUNDS[3:])
    return np.clip(a[:3], lo, hi), Rotation.from_quat(quat / norm), bool(a[7] >= 0.5)


def execute_keyframe(world: CabinetWorld, action, gripper_open: bool) -> bool:
    """Move to the keyframe's pose with the gripper as it is, then set the gripper. Returns the new state."""
    pos, rot, want_open = check_action(action)
    rot = nearest_mirror(rot, world.grip_pose()[1])  # the same grasp, by the shorter wrist turn
    move_to(world, pos, rot, GRIPPER_OPEN if gripper_open else GRIPPER_CLOSE)
    if want_open != gripper_open:
        set_gripper(world, GRIPPER_OPEN if want_open else GRIPPER_CLOSE)
    return want_open


class DrawerKeyframeEnv(gym.Env):
    """One episode = one drawer to open in one condition, at most `max_keyframes` actions."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 2}

    def __init__(self, condition: str = "open_drawer", drawer: str = "random", max_keyframes: int = schema.MAX_KEYFRAMES,
                 seed_offset: int = schema.EVAL_SEED_OFFSET, render_mode: str = "rgb_array", render_size: int = 256):
        draw_episode(0, condition, drawer)  # validates the names before any MuJoCo work
        if max_keyframes < 1:
            raise ValueError(f"max_keyframes must be at least 1 (actions per episode); got {max_keyframes}")
        self.condition, self.drawer, self.seed_offset = condition, drawer, seed_offset
        self.max_keyframes = max_keyframes
        self.render_mode, self.render_size = render_mode, render_size
        h, w = schema.IMAGE_HEIGHT, schema.IMAGE_WIDTH
        spaces = {
            "pixels": gym.spaces.Dict({cam: gym.spaces.Box(0, 255, (h, w, 3), np.uint8) for cam in schema.CAMERAS}),
            "agent_pos": gym.spaces.Box(-np.inf, np.inf, (schema.STATE_DIM,), np.float32),
        }
        for cam in schema.CAMERAS:
            spaces[schema.env_obs_key(schema.depth_key(cam))] = gym.spaces.Box(0, np.inf, (h, w, 1), np.float32)
            spaces[schema.env_obs_key(schema.intrinsics_key(cam))] = gym.spaces.Box(-np.inf, np.inf, (9,), np.float32)
            spaces[schema.env_obs_key(schema.extrinsics_key(cam))] = gym.spaces.Box(-np.inf, np.inf, (16,), np.float32)
        self.observation_space = gym.spaces.Dict(spaces)
        lo = np.array(list(schema.WORKSPACE_BOUNDS[:3]) + [-1] * 4 + [0, 0], np.float32)
        hi = np.array(list(schema.WORKSPACE_BOUNDS[3:]) + [1] * 4 + [1, 1], np.float32)
        self.action_space = gym.spaces.Box(lo, hi, dtype=np.float32)
        self.world: CabinetWorld | None = None
        self._gripper_open = True
        self._steps = 0
        self._next_seed = seed_offset

    @property
    def task_description(self) -> str:
        return schema.instruction(self.world.episode.drawer) if self.world else ""

    def _observation(self) -> dict:
        frames = self.world.render_frames()
        obs = {"pixels": {cam: f.rgb for cam, f in frames.items()},
               "agent_pos": self.world.state_vector(float(self._gripper_open), self._steps)}
        for cam, f in frames.items():
            obs[schema.env_obs_key(schema.depth_key(cam))] = f.depth
            obs[schema.env_obs_key(schema.intrinsics_key(cam))] = f.intrinsics.reshape(9)
            obs[schema.env_obs_key(schema.extrinsics_key(cam))] = f.extrinsics.reshape(16)
        return obs

    def reset(self, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        episode_seed = self.seed_offset + seed if seed is not None else self._next_seed
        self._next_seed = episode_seed + 1
        episode = draw_episode(episode_seed, self.condition, self.drawer)
        if self.world is None:
            self.world = CabinetWorld(episode)
        self.world.reset_episode(episode)
        self._gripper_open, self._steps = True, 0
        return self._observation(), {"task": self.task_description, "episode_seed": episode_seed,
                                     "drawer": episode.drawer, "is_success": False}

    def step(self, action):
        if self.world is None:
            raise RuntimeError("call reset() before step()")
        self._gripper_open = execute_keyframe(self.world, action, self._gripper_open)
        self._steps += 1
        success = self.world.success()
        truncated = self._steps >= self.max_keyframes and not success
        info = {"is_success": success, "task": self.task_description,
                "opening": self.world.drawer_opening(self.world.episode.drawer)}
        return self._observation(), float(success), success, truncated, info

    def render(self):
        s = self.render_size
        return render_cameras(self.world.sim, s, s, (RENDER_CAMERA,))[RENDER_CAMERA].rgb

    def close(self):
        if self.world is not None:
            self.world.close()
            self.world = None
