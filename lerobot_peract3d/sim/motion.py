"""Reaching a gripper pose through robosuite's OSC delta controller: the motion primitives of every world.

The experts' waypoints (`run_waypoints`) and the keyframe env's actions both run through `move_to` and
`set_gripper`, so a replayed keyframe moves the arm exactly as the demo did. They drive any `sim.world.World`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from lerobot_peract3d.keyframes import STOP_VELOCITY

OSC_POS_SCALE = 0.05  # metres per unit of OSC input (robosuite BASIC controller's output_max)
OSC_ROT_SCALE = 0.5  # radians per unit of OSC input
MAX_SPEED_M = 0.02  # path speed per control step (0.4 m/s at 20 Hz)
MAX_TURN_RAD = np.deg2rad(4.0)  # path turn rate per control step
POS_TOL_M = 0.006
ROT_TOL_RAD = np.deg2rad(4.0)
SETTLE_JOINT_VEL = STOP_VELOCITY  # at rest by the same rule that finds keyframes, so each settle is a stop
GRIPPER_OPEN, GRIPPER_CLOSE = -1.0, 1.0  # robosuite's gripper command

StepHook = Callable[[np.ndarray], None]  # called before each control step with the command about to be sent


@dataclass
class Waypoint:
    """One phase of a scripted expert: reach a pose with the gripper held, then optionally actuate the gripper."""

    name: str
    pos: np.ndarray
    rot: Rotation
    gripper: float  # OSC gripper command held while moving; GRIPPER_OPEN or GRIPPER_CLOSE
    then_gripper: float | None = None  # actuate the gripper to this once at the pose
    press: bool = False  # the pose lies inside what the arm pushes against: its keyframe is this pose as sent,
    # since the pose the arm stops at does not carry the force (`Demo.keyframe_action`)


def osc_command(world, target_pos: np.ndarray, target_rot: Rotation, gripper: float) -> np.ndarray:
    """One 7-D OSC delta that asks the controller for `target` now (clipped to its input range)."""
    pos, rot = world.grip_pose()
    dpos = np.clip((target_pos - pos) / OSC_POS_SCALE, -1.0, 1.0)
    drot = np.clip((target_rot * rot.inv()).as_rotvec() / OSC_ROT_SCALE, -1.0, 1.0)
    return np.concatenate([dpos, drot, [gripper]])


def step(world, command: np.ndarray, on_step: StepHook | None) -> None:
    """Send one command; `on_step` sees the state the command was chosen in (LeRobot's frame convention)."""
    if on_step is not None:
        on_step(command)
    world.step(command)


def move_to(world, target_pos, target_rot: Rotation, gripper: float, on_step: StepHook | None = None,
            max_steps: int = 150, settle_steps: int = 3) -> bool:
    """Follow a straight, slerped path to the target pose, then hold it until the arm is at rest.

    Returns whether the pose was reached within tolerance. The final `settle_steps` hold gives PerAct's
    keyframe heuristic the stop it looks for.
    """
    target_pos = np.asarray(target_pos, dtype=float)
    start_pos, start_rot = world.grip_pose()
    dist = np.linalg.norm(target_pos - start_pos)
    angle = (target_rot * start_rot.inv()).magnitude()
    n = int(np.ceil(max(dist / MAX_SPEED_M, angle / MAX_TURN_RAD, 1.0)))
    slerp = Slerp([0.0, 1.0], Rotation.concatenate([start_rot, target_rot]))
    steps = 0
    for i in range(1, n + 1):
        s = i / n
        step(world, osc_command(world, start_pos + s * (target_pos - start_pos), slerp(s), gripper), on_step)
        steps += 1
        if steps >= max_steps:
            break
    still = 0
    while steps < max_steps:
        step(world, osc_command(world, target_pos, target_rot, gripper), on_step)
        steps += 1
        pos, rot = world.grip_pose()
        at_pose = (np.linalg.norm(target_pos - pos) < POS_TOL_M and (target_rot * rot.inv()).magnitude() < ROT_TOL_RAD)
        at_rest = np.all(np.abs(world.joint_velocities()) < SETTLE_JOINT_VEL)
        still = still + 1 if at_rest else 0
        if still >= settle_steps and (at_pose or still >= 2 * settle_steps):
            return at_pose
    pos, rot = world.grip_pose()
    return bool(np.linalg.norm(target_pos - pos) < POS_TOL_M)


def set_gripper(world, gripper: float, on_step: StepHook | None = None, steps: int = 12) -> None:
    """Open or close the fingers while holding the current pose."""
    pos, rot = world.grip_pose()
    for _ in range(steps):
        step(world, osc_command(world, pos, rot, gripper), on_step)


def run_waypoints(world, waypoints: Iterable[Waypoint], on_step: StepHook | None = None) -> bool:
    """Execute an expert's waypoints in order; returns the world's success. `waypoints` may be a generator that
    reads the world between waypoints (where an object ended up after a grasp, say)."""
    for wp in waypoints:
        move_to(world, wp.pos, wp.rot, wp.gripper, on_step)
        if wp.then_gripper is not None:
            set_gripper(world, wp.then_gripper, on_step)
    return world.success()
