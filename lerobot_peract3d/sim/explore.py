"""Frames without an expert, in any world: a placed scene with the arm moved to sampled poses, each frame taken
once the arm is at rest there (`conversion.record --unlabeled`). Masked reconstruction learns from these; no
action is recorded, so nothing in them can be read as one.

Poses are drawn about the arm's start pose (`PoseRange`), so they stay where that world's arm works: within
`reach_m` per axis of it, turned about world z by up to `yaw_deg` and tilted by up to `tilt_deg`, the gripper
open or closed at random. The same motion primitives as the experts move the arm there.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from lerobot_peract3d.schema import FPS
from lerobot_peract3d.sim.motion import GRIPPER_CLOSE, GRIPPER_OPEN, move_to, set_gripper
from lerobot_peract3d.sim.world import World, state_vector

# second word of an exploration's seed sequence: its poses get a stream apart from the placement's draw
EXPLORE_STREAM = 7211
# a pose the arm has not reached within this many control steps is kept as it is where the arm stopped
MAX_STEPS_PER_POSE = 120


@dataclass(frozen=True)
class PoseRange:
    """Where the sampled poses lie, relative to the arm's start pose."""

    reach_m: tuple[float, float, float] = (0.2, 0.25, 0.15)  # half-range of the position per world axis
    yaw_deg: float = 60.0  # turn about world z, +-
    tilt_deg: float = 20.0  # tilt about a random horizontal axis, at most
    closed_prob: float = 0.5  # probability the gripper is closed at a pose


@dataclass
class Exploration:
    """One placement's unlabeled frames: what the recorder writes (states and the simulator's snapshots)."""

    episode: Any  # the world's episode description (its placement)
    instruction: str  # the scene's instruction, where the world has one
    states: np.ndarray  # (F, 11) observation.state at each kept frame
    sim_states: list[dict]  # (F) the simulator's state at each, for rendering it
    sim_time_s: np.ndarray  # (F,) seconds since the placement began

    @property
    def num_frames(self) -> int:
        return len(self.states)


def sample_pose(rng: np.random.Generator, start_pos: np.ndarray, start_rot: Rotation, bounds,
                span: PoseRange) -> tuple[np.ndarray, Rotation, float]:
    """One pose (position inside the scene bounds, orientation, gripper command) about the start pose."""
    lo, hi = np.asarray(bounds[:3]), np.asarray(bounds[3:])
    pos = np.clip(start_pos + rng.uniform(-1, 1, 3) * np.asarray(span.reach_m), lo + 0.05, hi - 0.05)
    axis = np.array([*rng.normal(size=2), 0.0])
    tilt = Rotation.from_rotvec(axis / max(np.linalg.norm(axis), 1e-9) * np.deg2rad(rng.uniform(0, span.tilt_deg)))
    yaw = Rotation.from_rotvec([0.0, 0.0, np.deg2rad(rng.uniform(-span.yaw_deg, span.yaw_deg))])
    gripper = GRIPPER_CLOSE if rng.random() < span.closed_prob else GRIPPER_OPEN
    return pos, yaw * tilt * start_rot, gripper


def explore(world: World, episode, seed: int, poses: int, span: PoseRange = PoseRange()) -> Exploration:
    """Place `episode`, keep its first frame, then move the arm to `poses` sampled poses and keep a frame at
    each. The poses depend on the seed alone."""
    rng = np.random.default_rng([seed, EXPLORE_STREAM])
    world.reset_episode(episode)
    start_pos, start_rot = world.grip_pose()
    states, sim_states, times = [], [], []

    def keep(gripper_open: float, reached: int) -> None:
        states.append(state_vector(world, gripper_open, reached))
        sim_states.append(world.sim_state())
        times.append(world.control_steps / FPS)

    keep(1.0, 0)
    for k in range(1, poses + 1):
        pos, rot, gripper = sample_pose(rng, start_pos, start_rot, world.scene_bounds, span)
        set_gripper(world, gripper)
        move_to(world, pos, rot, gripper, max_steps=MAX_STEPS_PER_POSE)
        keep(1.0 if gripper == GRIPPER_OPEN else 0.0, k)
    return Exploration(episode=episode, instruction=world.instruction, states=np.stack(states),
                       sim_states=sim_states, sim_time_s=np.asarray(times, np.float32))
