"""The scripted expert: opens the instructed drawer with a tilted pinch grasp, from privileged state.

A straight top-down hook only reaches the top drawer (the hand lands on the handles above the others), so the
hand is pitched toward the cabinet, pinches the bar from above-outside and below-inside, and pulls along the
drawer's axis. Each phase ends at rest, which is what PerAct's keyframe heuristic detects.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from lerobot_peract3d.gripper_symmetry import nearest_mirror
from lerobot_peract3d.sim.motion import GRIPPER_CLOSE, GRIPPER_OPEN, Waypoint

PITCH_DEG = 30.0  # approach's angle below horizontal: at 45 deg the palm hits the handle above (0.15 m)
PREGRASP_M = 0.10  # stand-off along the approach before the grasp
GRASP_DEPTH_M = 0.004  # grip site this far past the bar's axis along the approach
PULL_M = 0.21  # how far the hand pulls along the drawer axis
RETREAT_M = 0.10


def grasp_rotation(out_axis: np.ndarray, current: Rotation, pitch_deg: float | None = None) -> Rotation:
    """Grip-site orientation: approach (site z) pitched down toward the cabinet, site y along the bar.

    The Panda's fingers close along the site's x axis, which therefore lies in the vertical plane of the
    drawer axis, across the bar. Of the two mirror choices, the one nearer the current wrist is taken.
    """
    n = np.array([out_axis[0], out_axis[1], 0.0])
    n /= np.linalg.norm(n)
    up = np.array([0.0, 0.0, 1.0])
    pitch = np.deg2rad(PITCH_DEG if pitch_deg is None else pitch_deg)
    approach = -np.cos(pitch) * n - np.sin(pitch) * up
    bar = np.cross(up, n)
    grasp = Rotation.from_matrix(np.stack([np.cross(bar, approach), bar, approach], axis=1))
    return nearest_mirror(grasp, current)  # the other mirror has bar and closing axis negated


def plan(world) -> list[Waypoint]:
    """The expert's waypoints for the world's current episode."""
    drawer = world.episode.drawer
    handle = world.handle_pos(drawer)
    out = world.drawer_out_axis()
    _, current = world.grip_pose()
    rot = grasp_rotation(out, current)
    approach = rot.as_matrix()[:, 2]
    grasp = handle + GRASP_DEPTH_M * approach
    pulled = grasp + PULL_M * out
    return [
        Waypoint("pregrasp", handle - PREGRASP_M * approach, rot, GRIPPER_OPEN),
        Waypoint("grasp", grasp, rot, GRIPPER_OPEN, then_gripper=GRIPPER_CLOSE),
        Waypoint("pull", pulled, rot, GRIPPER_CLOSE, then_gripper=GRIPPER_OPEN),
        Waypoint("retreat", pulled - RETREAT_M * approach, rot, GRIPPER_OPEN),
    ]
