"""PerAct's keyframe heuristic, shared by the recorder, the replay check and anyone else who needs keyframes."""

from __future__ import annotations

import numpy as np

from lerobot_peract3d.schema import MAX_KEYFRAMES

STOP_VELOCITY = 0.1  # rad/s: every joint this close to zero counts as stopped
STOP_COOLDOWN = 4  # frames after a stop before another stop may fire
MERGE_POS_M = 0.02  # a keyframe this close to the previous one, with the same gripper state, adds nothing
MERGE_ROT_RAD = np.deg2rad(5.0)


def _quat_angle(q1: np.ndarray, q2: np.ndarray) -> float:
    dot = abs(float(np.dot(q1 / np.linalg.norm(q1), q2 / np.linalg.norm(q2))))
    return 2.0 * float(np.arccos(min(1.0, dot)))


def find_keyframes(joint_vel: np.ndarray, gripper_open: np.ndarray, eef_pos: np.ndarray | None = None,
                   eef_quat: np.ndarray | None = None) -> list[int]:
    """Indices of keyframes in one demo.

    joint_vel (T, J), gripper_open (T,) in {0, 1}; optional eef_pos (T, 3) and eef_quat (T, 4) merge the
    bursts the rule fires while the arm rests at one pose, and move each gripper change to the end of its rest.
    Rule (PerAct): frame i > 0 is a keyframe if the gripper state changed at i, or i is the last frame, or the
    arm stopped (all joint velocities near zero, gripper unchanged over i-2..i+1, not the second-to-last
    frame, at least STOP_COOLDOWN frames since the last stop). If the last two are adjacent, the earlier goes.
    A demo that starts at rest (real robots usually do) gets no stop keyframe before its first frame with motion:
    "stay where you are" is no action to learn.
    """
    joint_vel = np.asarray(joint_vel, dtype=float)
    grip = np.asarray(gripper_open).reshape(-1).astype(int)
    n = len(grip)
    if joint_vel.ndim != 2 or joint_vel.shape[0] != n:
        raise ValueError(f"joint_vel must be (T, J) with T={n}, got {joint_vel.shape}")
    if n < 2:
        raise ValueError(f"a demo needs at least 2 frames, got {n}")
    keyframes: list[int] = []
    cooldown = 0
    moving = np.any(np.abs(joint_vel) >= STOP_VELOCITY, axis=1)  # (T,)
    first_motion = int(np.argmax(moving)) if moving.any() else n
    for i in range(1, n):
        changed = grip[i] != grip[i - 1]
        window = grip[max(0, i - 2): min(n, i + 2)]
        small = bool(np.all(np.abs(joint_vel[i]) < STOP_VELOCITY))
        stopped = (small and first_motion < i < n - 2 and bool(np.all(window == grip[i]))
                   and cooldown <= 0)
        cooldown = STOP_COOLDOWN if stopped else cooldown - 1
        if changed or stopped or i == n - 1:
            keyframes.append(i)
    if len(keyframes) > 1 and keyframes[-1] - 1 == keyframes[-2]:
        keyframes.pop(-2)
    if eef_pos is None:
        return keyframes
    merged = [keyframes[0]]
    for k in keyframes[1:]:
        prev = merged[-1]
        same_pose = np.linalg.norm(eef_pos[k] - eef_pos[prev]) < MERGE_POS_M and (
            eef_quat is None or _quat_angle(eef_quat[k], eef_quat[prev]) < MERGE_ROT_RAD)
        if not (same_pose and grip[k] == grip[prev]):
            merged.append(k)
    # a gripper change's keyframe moves to the last frame of the rest that follows it: the fingers have finished
    # moving there, which is what an executor that actuates the gripper and then observes sees (at the change
    # itself the fingers are still where they were, and the observation looks like the keyframe before)
    for j, k in enumerate(merged):
        if grip[k] == grip[k - 1]:
            continue
        end = merged[j + 1] - 1 if j + 1 < len(merged) else n - 1
        while k < end and grip[k + 1] == grip[k] and np.all(np.abs(joint_vel[k + 1]) < STOP_VELOCITY):
            k += 1
        merged[j] = k
    return merged


def arrived_frames(keyframes: list[int], gripper_open: np.ndarray, eef_pos: np.ndarray,
                   eef_quat: np.ndarray) -> np.ndarray:
    """(T,) bool: frames, other than the first and the keyframes, that already hold their next keyframe's pose
    (within MERGE_POS_M and MERGE_ROT_RAD) and gripper state.

    Their action is "stay where you are", the same no-action the merge rule drops, and they look like the
    keyframe they precede while that one targets the keyframe after it. A slow or wobbly arrival (the arm near
    its reach, e.g. at a top drawer) makes many of them among PerAct's every-N-th replay frames. Leaving them out
    did not help on the validation seeds (docs/results/top_drawer.md), so the recorder keeps them by default."""
    grip = np.asarray(gripper_open).reshape(-1).astype(int)
    n = len(grip)
    nxt = next_keyframe_index(n, keyframes)
    close = np.linalg.norm(eef_pos - eef_pos[nxt], axis=-1) < MERGE_POS_M  # (T,)
    turned = np.array([_quat_angle(eef_quat[t], eef_quat[nxt[t]]) for t in range(n)])
    out = close & (turned < MERGE_ROT_RAD) & (grip == grip[nxt])
    out[0] = False
    out[np.asarray(keyframes, dtype=int)] = False
    return out


def peract_time(keyframes_reached):
    """PerAct's time input, 1 - 2 k / K for k keyframes reached (capped at K = schema.MAX_KEYFRAMES): the one
    formula the recorder's states and the eval env's observations share. Scalar or array in, same out."""
    return 1.0 - 2.0 * np.minimum(keyframes_reached, MAX_KEYFRAMES) / MAX_KEYFRAMES


def replay_frames(num_frames: int, keyframes: list[int], every: int) -> list[int]:
    """PerAct's demo augmentation: the first frame, every keyframe and every `every`-th frame, in order."""
    if every < 1:
        raise ValueError(f"every must be at least 1, got {every}")
    return sorted({0, *keyframes, *range(0, num_frames, every)})


def next_keyframe_index(num_frames: int, keyframes: list[int]) -> np.ndarray:
    """For every frame, the first keyframe strictly after it (the last keyframe for frames at or past it)."""
    if not keyframes:
        raise ValueError("no keyframes")
    kf = np.asarray(sorted(keyframes))
    idx = np.searchsorted(kf, np.arange(num_frames), side="right")
    return kf[np.minimum(idx, len(kf) - 1)]
