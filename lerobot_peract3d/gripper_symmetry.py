"""The parallel gripper's half-turn symmetry: a grasp rotated 180 deg about the approach axis is the same grasp.

The expert takes, of the two mirror grasps, the one nearer the wrist it starts from; from the Panda's home the two
are equally far at cabinet yaw 0, so the demos' rotations jump by 180 deg in the middle of the yaw range, and
three independent euler classifiers then mix the two branches into a rotation that is neither. So the policy
learns one canonical branch (the closing axis, grip-site x, points up), and the executor reaches whichever
mirror is nearer the current wrist, as the expert did.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

HALF_TURN = Rotation.from_rotvec([0.0, 0.0, np.pi])  # about the grip site's z (approach) axis


def canonical_grasp(rot: Rotation) -> Rotation:
    """Of rot and its mirror, the one whose closing axis (site x) has a non-negative world z; batched."""
    flip = rot.as_matrix().reshape(-1, 3, 3)[:, 2, 0] < 0  # (B,)
    mirrored = rot * HALF_TURN
    quat = np.where(flip[:, None], mirrored.as_quat().reshape(-1, 4), rot.as_quat().reshape(-1, 4))
    return Rotation.from_quat(quat if not rot.single else quat[0])


def nearest_mirror(rot: Rotation, current: Rotation) -> Rotation:
    """Of rot and its mirror, the one the wrist reaches with the smaller turn from `current` (single rotations)."""
    mirrored = rot * HALF_TURN
    return rot if (rot * current.inv()).magnitude() <= (mirrored * current.inv()).magnitude() else mirrored
