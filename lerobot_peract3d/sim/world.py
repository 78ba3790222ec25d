"""What a simulated world gives the shared parts: the motion primitives, the experts' runner, the recorder and the
keyframe env drive any world through this interface and know no world's internals.

A world is a robosuite scene with a Panda driven by robosuite's OSC_POSE delta controller at 20 Hz. It places a
scene for an episode, steps one control command, reads the arm, renders its cameras (RGB, metric depth and
calibration in the project's convention, `sim.cameras.CameraFrame`) and says whether the task succeeded.
`RobosuiteArm` reads the arm of any robosuite env; `state_vector` is the one observation.state a world gives.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol, runtime_checkable

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from lerobot_peract3d import schema
from lerobot_peract3d.keyframes import peract_time
from lerobot_peract3d.sim.cameras import CameraFrame


@runtime_checkable
class World(Protocol):
    """The interface; `sim.drawer.world.CabinetWorld` and `sim.libero.world.LiberoWorld` implement it."""

    cameras: tuple[str, ...]  # the rig, by the names the dataset's features use
    image_size: tuple[int, int]  # (H, W) of every camera
    scene_bounds: tuple[float, ...]  # the policy's workspace (x_min, y_min, z_min, x_max, y_max, z_max), metres
    source: str  # the datasets' source (schema.SOURCES)

    def reset_episode(self, episode: Any) -> None:
        """Place the episode's scene (the world's own episode type) with the arm at its start pose."""

    @property
    def instruction(self) -> str:
        """The current episode's instruction (the dataset's `task`)."""

    @property
    def control_steps(self) -> int:
        """Control steps since the episode began (after any settling the world does at reset)."""

    def step(self, command: np.ndarray) -> None:
        """One control step: a 7-D OSC delta (dx, dy, dz, dax, day, daz in [-1, 1]; gripper -1 open, +1 close)."""

    def grip_pose(self) -> tuple[np.ndarray, Rotation]:
        """The grip site's world position and orientation (the site the OSC controller tracks)."""

    def finger_qpos(self) -> np.ndarray:
        """(2,) finger joints, metres: left >= 0, right <= 0."""

    def joint_velocities(self) -> np.ndarray:
        """(7,) arm joint velocities, rad/s (PerAct's keyframe rule reads them)."""

    def robot_in_contact(self) -> bool:
        """The robot touches the scene's objects or fixtures (the demos' ignore-collision label)."""

    def success(self) -> bool:
        """The episode's task is done."""

    def fixture_joints(self) -> dict[str, float]:
        """Every hinge and slide joint outside the robot (drawers, knobs, doors) -> its position (m or rad): what a
        task did to the scene, for diagnosing an episode (the success test reads some of them)."""

    def render_frames(self, cameras: Sequence[str] | None = None, size: tuple[int, int] | None = None
                      ) -> dict[str, CameraFrame]:
        """RGB, metric depth and calibration of `cameras` (default: the whole rig) now, at `size` (H, W; default
        image_size: other sizes are for videos)."""

    def sim_state(self) -> dict[str, np.ndarray]:
        """A snapshot of the simulator: what `restore_sim_state` needs to render this instant again."""

    def restore_sim_state(self, state: dict[str, np.ndarray]) -> None:
        """Put the simulator back to a `sim_state`, for rendering it (not for stepping on)."""

    def close(self) -> None:
        """Free the simulator and its renderer."""


# What MuJoCo's renderer and robosuite's camera calibration read of the simulator's data: positions and
# orientations as the last control step left them. robosuite's lite physics leaves these one substep behind qpos
# (mj_step1 computes them, mj_step2 integrates), so they are kept as they are rather than recomputed from qpos:
# a frame rendered from a snapshot is the frame rendered live, bit for bit.
RENDERED_STATE = ("qpos", "qvel", "xpos", "xquat", "xmat", "geom_xpos", "geom_xmat", "site_xpos", "site_xmat",
                  "cam_xpos", "cam_xmat", "light_xpos", "light_xdir")


class RobosuiteArm:
    """The arm readouts of a world built on a robosuite env with one Panda (`robosuite_env`)."""

    @property
    def robosuite_env(self):
        raise NotImplementedError

    def grip_pose(self) -> tuple[np.ndarray, Rotation]:
        env = self.robosuite_env
        site = env.robots[0].eef_site_id["right"]
        pos = np.array(env.sim.data.site_xpos[site])
        return pos, Rotation.from_matrix(np.array(env.sim.data.site_xmat[site]).reshape(3, 3))

    def finger_qpos(self) -> np.ndarray:
        env = self.robosuite_env
        return np.array(env.sim.data.qpos[env.robots[0]._ref_gripper_joint_pos_indexes["right"]])

    def joint_velocities(self) -> np.ndarray:
        env = self.robosuite_env
        return np.array(env.sim.data.qvel[env.robots[0]._ref_joint_vel_indexes])

    def fixture_joints(self) -> dict[str, float]:
        env = self.robosuite_env
        model, data = env.sim.model, env.sim.data
        robot = env.robots[0]
        prefixes = (robot.robot_model.naming_prefix, robot.gripper["right"].naming_prefix)
        hinge_or_slide = (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE)
        return {name: float(data.qpos[model.jnt_qposadr[j]]) for j in range(model.njnt)
                if model.jnt_type[j] in hinge_or_slide and not (name := model.joint_id2name(j)).startswith(prefixes)}

    def sim_state(self) -> dict[str, np.ndarray]:
        data = self.robosuite_env.sim.data._data
        return {name: getattr(data, name).copy() for name in RENDERED_STATE}

    def restore_sim_state(self, state: dict[str, np.ndarray]) -> None:
        data = self.robosuite_env.sim.data._data
        for name, value in state.items():
            getattr(data, name)[...] = value


def state_vector(world: World, gripper_open: float, keyframes_reached: int) -> np.ndarray:
    """observation.state (schema.STATE_NAMES): grip pose, gripper state, fingers, PerAct's time."""
    pos, rot = world.grip_pose()
    state = np.concatenate([pos, rot.as_quat(), [gripper_open], world.finger_qpos(),
                            [peract_time(keyframes_reached)]])
    assert state.shape == (schema.STATE_DIM,)
    return state.astype(np.float32)
