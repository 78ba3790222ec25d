"""One expert demonstration in any world, step by step, with its keyframes and keyframe actions.

The recorder writes these to a dataset; the expert check replays their keyframes. Frame t is the state in which
command t was chosen (LeRobot's convention). The simulator's state is kept at every frame and the cameras render
afterwards only the frames that are stored (`render_demo_frames`): the same pixels as rendering while the expert
runs, at a fraction of the cost when PerAct's replay keeps one frame in ten.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lerobot_peract3d.keyframes import (
    STOP_VELOCITY, arrived_frames, find_keyframes, next_keyframe_index, peract_time,
)
from lerobot_peract3d.schema import ACTION_DIM, STATE_SLICES
from lerobot_peract3d.sim.cameras import CameraFrame
from lerobot_peract3d.sim.motion import GRIPPER_OPEN, Waypoint, run_waypoints
from lerobot_peract3d.sim.world import World, state_vector

Expert = Callable[[World], Iterable[Waypoint]]  # a world's scripted expert: its waypoints for the current episode


@dataclass
class Demo:
    episode: Any  # the world's episode description
    instruction: str
    success: bool
    states: np.ndarray  # (T, 11) observation.state, time filled in from the keyframes
    commands: np.ndarray  # (T, 7) the OSC command sent at each frame
    joint_vel: np.ndarray  # (T, 7)
    gripper_open: np.ndarray  # (T,) 1 if the command at t opens the gripper
    contact: np.ndarray  # (T,) robot touching the scene
    sim_states: list[np.ndarray]  # (T) the simulator's state at each frame, for rendering it later
    press_pose: np.ndarray  # (T, 7) position + xyzw quaternion of the pressing waypoint each frame runs
    # (`Waypoint.press`), NaN where the waypoint does not press
    waypoints: list[str]  # (T) the name of the waypoint each frame runs (as press_pose assigns frames)
    keyframes: list[int] = field(default_factory=list)

    @property
    def num_frames(self) -> int:
        return len(self.states)

    def keyframe_action(self, k: int) -> np.ndarray:
        """9-D action of keyframe index k (into self.keyframes): its grip pose (the pose as sent where the
        waypoint presses, else as reached), gripper, ignore-collision."""
        kf = self.keyframes
        t = kf[k]
        start = kf[k - 1] + 1 if k > 0 else 0
        ignore_collision = float(self.contact[start: t + 1].any())
        pos = self.states[t, STATE_SLICES["eef_pos"]]
        quat = self.states[t, STATE_SLICES["eef_quat"]]
        if np.isfinite(self.press_pose[t]).all():
            pos, quat = self.press_pose[t, :3], self.press_pose[t, 3:]
        action = np.concatenate([pos, quat, [self.gripper_open[t], ignore_collision]]).astype(np.float32)
        assert action.shape == (ACTION_DIM,)
        return action

    def keyframe_actions(self) -> np.ndarray:
        return np.stack([self.keyframe_action(k) for k in range(len(self.keyframes))])

    def arrived_frames(self) -> np.ndarray:
        """(T,) bool: the frames whose action is to stay where they are (keyframes.arrived_frames)."""
        return arrived_frames(self.keyframes, self.gripper_open, self.states[:, STATE_SLICES["eef_pos"]],
                              self.states[:, STATE_SLICES["eef_quat"]])

    def keyframe_names(self) -> list[str]:
        """What each keyframe is, for reports: "close" or "release" where the gripper changes, else the name of
        the waypoint it ends (the drawer's: schema.EXPERT_KEYFRAME_NAMES)."""
        names, was_open = [], 1.0  # a demo starts with the gripper open (record_demo)
        for t in self.keyframes:
            is_open = float(self.gripper_open[t])
            names.append(self.waypoints[t] if is_open == was_open else "release" if is_open else "close")
            was_open = is_open
        return names

    def frame_actions(self) -> np.ndarray:
        """(T, 9): every frame's target is the next keyframe after it (PerAct's demo augmentation)."""
        nxt = next_keyframe_index(self.num_frames, self.keyframes)
        by_frame = {t: a for t, a in zip(self.keyframes, self.keyframe_actions())}
        return np.stack([by_frame[int(t)] for t in nxt])


def record_demo(world: World, episode, expert: Expert) -> Demo:
    """Reset to `episode`, run the expert, and keep every control step (cameras: `render_demo_frames`)."""
    world.reset_episode(episode)
    states, commands, joint_vel, grip, contact, sim_states, press_pose = [], [], [], [], [], [], []
    last_open = [1.0]
    no_press = np.full(7, np.nan)
    # the press pose and name of the waypoint being run; whether the arm has moved in it
    current = [no_press, "", False]
    waypoint_names = []

    def tracked(waypoints: Iterable[Waypoint]) -> Iterator[Waypoint]:
        for wp in waypoints:
            current[:] = [np.concatenate([wp.pos, wp.rot.as_quat()]) if wp.press else no_press, wp.name, False]
            yield wp

    def on_step(command: np.ndarray) -> None:
        states.append(state_vector(world, last_open[0], 0))
        commands.append(command.astype(np.float32))
        joint_vel.append(world.joint_velocities())
        is_open = 1.0 if command[-1] == GRIPPER_OPEN else 0.0
        grip.append(is_open)
        last_open[0] = is_open
        contact.append(world.robot_in_contact())
        sim_states.append(world.sim_state())
        # a waypoint's frames before the arm moves belong to the rest before it, where a gripper change's
        # keyframe ends (keyframes.find_keyframes), so they press as that rest's waypoint did
        current[2] = current[2] or bool(np.any(np.abs(joint_vel[-1]) >= STOP_VELOCITY))
        press_pose.append(current[0] if current[2] else press_pose[-1] if press_pose else no_press)
        waypoint_names.append(current[1] if current[2] or not waypoint_names else waypoint_names[-1])

    success = run_waypoints(world, tracked(expert(world)), on_step)
    demo = Demo(episode=episode, instruction=world.instruction, success=success, states=np.stack(states),
                commands=np.stack(commands), joint_vel=np.stack(joint_vel), gripper_open=np.asarray(grip),
                contact=np.asarray(contact), sim_states=sim_states, press_pose=np.stack(press_pose),
                waypoints=waypoint_names)
    demo.keyframes = find_keyframes(demo.joint_vel, demo.gripper_open, demo.states[:, :3], demo.states[:, 3:7])
    # PerAct's time input: 1 - 2 k / K with k the keyframes reached so far (the same count the eval env uses)
    reached = np.searchsorted(np.asarray(demo.keyframes), np.arange(demo.num_frames), side="right")
    demo.states[:, STATE_SLICES["time"]] = peract_time(reached)[:, None]
    return demo


def render_demo_frames(world: World, demo, frames: Iterable[int]) -> dict[int, dict[str, CameraFrame]]:
    """Frame t -> its cameras, rendered from the simulator's state at t (`demo`: a Demo, or any recording
    with its `sim_states`, e.g. sim.explore.Exploration). Leaves the world at the last of them:
    reset it before stepping again."""
    out = {}
    for t in frames:
        world.restore_sim_state(demo.sim_states[t])
        out[t] = world.render_frames()
    return out
