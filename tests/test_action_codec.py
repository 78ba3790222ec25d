"""ActionCodec: round trips within half a voxel and half a bin, and errors that name the problem."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from lerobot_peract3d import schema
from lerobot_peract3d.action_codec import ActionCodec
from lerobot_peract3d.gripper_symmetry import HALF_TURN, canonical_grasp, nearest_mirror


def random_actions(n, bounds, seed=0):
    rng = np.random.default_rng(seed)
    lo, hi = np.array(bounds[:3]), np.array(bounds[3:])
    pos = rng.uniform(lo, hi - 1e-6, size=(n, 3))
    quat = Rotation.random(n, random_state=seed).as_quat()
    quat[: n // 2] *= -1  # both signs of the same rotation
    rest = rng.integers(0, 2, size=(n, 2))
    return torch.tensor(np.concatenate([pos, quat, rest], 1), dtype=torch.float32)


@pytest.mark.parametrize("grid", [100, 40])
def test_round_trip(grid):
    codec = ActionCodec(schema.WORKSPACE_BOUNDS, grid, 5.0)
    action = random_actions(500, schema.WORKSPACE_BOUNDS, seed=grid)
    tg = codec.encode(action)
    assert tg.voxel.shape == (500, 3) and tg.rotation.shape == (500, 3)
    lo = torch.tensor(schema.WORKSPACE_BOUNDS[:3], dtype=torch.float64)
    size = (torch.tensor(schema.WORKSPACE_BOUNDS[3:], dtype=torch.float64) - lo) / grid
    assert torch.equal(tg.voxel, torch.floor((action[:, :3].double() - lo) / size).long())  # the containing voxel
    back = codec.action_from_classes(tg.voxel, tg.rotation, tg.gripper, tg.collision)
    assert back.shape == (500, schema.ACTION_DIM)
    half_voxel = (torch.tensor(schema.WORKSPACE_BOUNDS[3:]) - torch.tensor(schema.WORKSPACE_BOUNDS[:3])) / grid / 2
    assert ((back[:, :3] - action[:, :3]).abs() <= half_voxel + 1e-5).all()
    # rotation: the decoded euler angles are within half a bin of the originals, axis by axis
    r_in = canonical_grasp(Rotation.from_quat(action[:, 3:7].double().numpy()))  # the branch the codec learns
    e_in = r_in.as_euler("xyz", degrees=True)
    e_bin = tg.rotation.double().numpy() * 5.0  # bins are centred on multiples of 5 deg (rounding)
    diff = (e_in - e_bin + 180.0) % 360.0 - 180.0
    assert np.abs(diff).max() <= 2.5 + 1e-6
    # the decoded quaternion is unit, w >= 0, and is that bin-centre rotation
    q = back[:, 3:7].double().numpy()
    assert np.allclose(np.linalg.norm(q, axis=1), 1, atol=1e-5) and (q[:, 3] >= 0).all()
    r_bin = Rotation.from_euler("xyz", e_bin, degrees=True)
    assert (r_bin.inv() * Rotation.from_quat(q)).magnitude().max() < 1e-4
    assert ((r_in.inv() * Rotation.from_quat(q)).magnitude() <= np.radians(3 * 2.5) + 1e-6).all()
    assert torch.equal(back[:, 7:], action[:, 7:])


def test_gripper_half_turn_symmetry():
    """Both mirrors of a grasp encode to the same bins; the executor picks the mirror nearer the wrist."""
    rots = Rotation.random(200, random_state=3)
    canon = canonical_grasp(rots)
    assert (canon.as_matrix()[:, 2, 0] >= 0).all()
    # canon is rots or its half turn about the approach axis
    rel = (rots.inv() * canon).magnitude()
    assert np.all((rel < 1e-9) | (np.abs(rel - np.pi) < 1e-9))
    assert np.allclose((canonical_grasp(rots * HALF_TURN).inv() * canon).magnitude(), 0, atol=1e-9)
    codec = ActionCodec(schema.WORKSPACE_BOUNDS, 100, 5.0)
    action = random_actions(200, schema.WORKSPACE_BOUNDS, seed=1)
    mirrored = action.clone()
    mirrored[:, 3:7] = torch.from_numpy((Rotation.from_quat(action[:, 3:7].double().numpy()) * HALF_TURN).as_quat())
    assert torch.equal(codec.encode(action).rotation, codec.encode(mirrored).rotation)
    wrist = Rotation.from_euler("xyz", [180, 0, 90], degrees=True)
    grasp = Rotation.from_euler("xyz", [180, -60, 10], degrees=True)
    for r in (grasp, grasp * HALF_TURN):
        near = nearest_mirror(r, wrist)
        assert (near * wrist.inv()).magnitude() <= min((grasp * wrist.inv()).magnitude(),
                                                       (grasp * HALF_TURN * wrist.inv()).magnitude()) + 1e-9


def test_axis_aligned_rotations_keep_one_bin_under_noise():
    """The expert's grasp has roll 180 deg, pitch -60 deg: noise of 0.5 deg either side must not flip classes."""
    codec = ActionCodec(schema.WORKSPACE_BOUNDS, 100, 5.0)
    eulers = np.array([[180.0, -60.0, 20.0]]) + np.array([[-0.5, 0.5, 0.0], [0.5, -0.5, 0.0], [0.0, 0.0, 0.0]])
    action = torch.zeros(3, schema.ACTION_DIM)
    action[:, :3] = torch.tensor([0.1, 0.0, 1.0])
    action[:, 3:7] = torch.from_numpy(Rotation.from_euler("xyz", eulers, degrees=True).as_quat()).float()
    bins = codec.encode(action).rotation
    assert (bins == bins[2]).all() and bins[2].tolist() == [36, 60, 4]


def test_flat_index_is_raster():
    codec = ActionCodec(schema.WORKSPACE_BOUNDS, 100, 5.0)
    tg = codec.encode(random_actions(20, schema.WORKSPACE_BOUNDS))
    v = tg.voxel
    assert torch.equal(tg.flat_index, (v[:, 0] * 100 + v[:, 1]) * 100 + v[:, 2])


def test_errors_name_the_problem():
    codec = ActionCodec(schema.WORKSPACE_BOUNDS, 100, 5.0)
    good = random_actions(4, schema.WORKSPACE_BOUNDS)
    bad = good.clone()
    bad[2, 1] = float("nan")
    with pytest.raises(ValueError, match=r"NaN.*rows \[2\]"):
        codec.encode(bad)
    bad = good.clone()
    bad[1, 3:7] *= 2.0
    with pytest.raises(ValueError, match=r"quaternion.*not unit.*rows \[1\]"):
        codec.encode(bad)
    bad = good.clone()
    bad[3, 2] = schema.WORKSPACE_BOUNDS[5] + 0.01
    with pytest.raises(ValueError, match=r"outside the workspace bounds.*rows \[3\]"):
        codec.encode(bad)
    with pytest.raises(ValueError, match=r"\(B, 9\)"):
        codec.encode(good[:, :7])
    with pytest.raises(ValueError, match="divide 360"):
        ActionCodec(schema.WORKSPACE_BOUNDS, 100, 7.0)
