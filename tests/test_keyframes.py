import numpy as np
import pytest

from lerobot_peract3d.keyframes import find_keyframes, next_keyframe_index


def _moving(n):
    return np.ones((n, 7))


def test_gripper_change_stop_and_last_frame_are_keyframes():
    vel = _moving(40)
    vel[10:20] = 0.0  # a rest
    grip = np.ones(40)
    grip[25:] = 0  # gripper closes at 25
    kf = find_keyframes(vel, grip)
    assert 10 in kf and 25 in kf and kf[-1] == 39
    # the rest fires again after the cooldown, as PerAct's rule does; merging by pose removes the repeats
    assert 15 in kf
    pos = np.zeros((40, 3))
    pos[20:] = 0.3
    merged = find_keyframes(vel, grip, eef_pos=pos)
    assert 15 not in merged and 10 in merged and 25 in merged


def test_gripper_change_moves_to_the_end_of_its_rest():
    """With poses given, the keyframe of a gripper change is the last still frame after it (fingers done)."""
    vel = _moving(40)
    vel[10:22] = 0.0  # the arm rests 10..21: arrives, then closes the gripper at 14
    grip = np.ones(40)
    grip[14:] = 0
    pos = np.zeros((40, 3))
    pos[22:] = 0.3
    kf = find_keyframes(vel, grip, eef_pos=pos)
    assert 10 in kf and 21 in kf and 14 not in kf and kf[-1] == 39
    assert 14 in find_keyframes(vel, grip)  # PerAct's raw rule keeps the change itself


def test_adjacent_last_two_keep_the_later():
    vel = _moving(10)
    grip = np.ones(10)
    grip[8:] = 0  # change at 8, last frame 9
    assert find_keyframes(vel, grip) == [9]


def test_next_keyframe_index_points_strictly_ahead():
    nxt = next_keyframe_index(8, [2, 5, 7])
    assert nxt.tolist() == [2, 2, 5, 5, 5, 7, 7, 7]


def test_bad_shapes_are_named():
    with pytest.raises(ValueError, match="joint_vel"):
        find_keyframes(np.zeros((5, 7)), np.ones(6))


@pytest.mark.parametrize("rest", [1, 2, 3, 4, 5])
def test_no_keyframe_in_the_initial_rest(rest):
    """A demo that starts at rest for `rest` frames: the first keyframe is the robot's first real stop, never a
    frame of the initial rest ("stay where you are")."""
    vel = _moving(40)
    vel[:rest] = 0.0
    vel[18:24] = 0.0  # the first real stop
    grip = np.ones(40)
    kf = find_keyframes(vel, grip)
    assert kf[0] == 18 and kf[-1] == 39, kf
    # the same demo starting in motion has the same keyframes: only the initial rest is affected
    moving_from_start = _moving(40)
    moving_from_start[18:24] = 0.0
    assert find_keyframes(moving_from_start, grip) == kf


def test_gripper_change_in_the_initial_rest_is_still_a_keyframe():
    vel = _moving(30)
    vel[:6] = 0.0
    grip = np.ones(30)
    grip[3:] = 0  # the gripper closes before the arm moves
    assert 3 in find_keyframes(vel, grip)


def test_arrived_frames_are_the_stays_before_a_keyframe():
    """A frame already at its next keyframe's pose and gripper is "arrived"; the first frame, the keyframes,
    frames still on their way and frames whose gripper differs from their keyframe's are not."""
    from lerobot_peract3d.keyframes import arrived_frames

    n = 12
    pos = np.zeros((n, 3))
    pos[:4, 0] = [0.0, 0.1, 0.2, 0.29]  # 0..3 approach the pose of keyframe 5
    pos[4:6, 0] = 0.3  # 4 settled (arrived), 5 the keyframe
    pos[6:, 0] = 0.3 + np.arange(1, 7) * 0.05  # then on to the last frame
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    quat[4] = [0.0, 0.0, np.sin(np.deg2rad(1)), np.cos(np.deg2rad(1))]  # 2 deg off: still arrived
    quat[3] = [0.0, 0.0, np.sin(np.deg2rad(10)), np.cos(np.deg2rad(10))]  # 20 deg off, 1 cm away: not arrived
    grip = np.ones(n)
    keyframes = [5, 11]
    got = arrived_frames(keyframes, grip, pos, quat)
    assert got.tolist() == [i == 4 for i in range(n)]
    grip[4:6] = 0  # the gripper closes at 4: frame 4 holds keyframe 5's gripper state, so still arrived
    assert arrived_frames(keyframes, grip, pos, quat)[4]
    grip[4] = 1  # frame 4 open, its keyframe closed: the action changes the gripper, so it is no stay
    assert not arrived_frames(keyframes, grip, pos, quat)[4]
    pos[0] = pos[5]  # the first frame is always kept, even at rest on its keyframe
    assert not arrived_frames(keyframes, np.ones(n), pos, quat)[0]
