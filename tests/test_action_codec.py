"""ActionCodec: round trips within half a voxel and half a bin, and errors that name the problem."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from lerobot_peract3d import schema
from lerobot_peract3d.action_codec import ActionCodec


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
    assert (tg.voxel >= 0).all() and (tg.voxel < grid).all()
    assert (tg.rotation >= 0).all() and (tg.rotation < 72).all()
    back = codec.decode(tg.voxel, tg.rotation, tg.gripper, tg.collision)
    assert back.shape == (500, schema.ACTION_DIM)
    half_voxel = (torch.tensor(schema.WORKSPACE_BOUNDS[3:]) - torch.tensor(schema.WORKSPACE_BOUNDS[:3])) / grid / 2
    assert ((back[:, :3] - action[:, :3]).abs() <= half_voxel + 1e-5).all()
    # rotation: the decoded euler angles are within half a bin of the originals, axis by axis
    e_in = Rotation.from_quat(action[:, 3:7].double().numpy()).as_euler("xyz", degrees=True)
    e_bin = (tg.rotation.double().numpy() + 0.5) * 5.0
    diff = (e_in - e_bin + 180.0) % 360.0 - 180.0
    assert np.abs(diff).max() <= 2.5 + 1e-6
    # the decoded quaternion is unit, w >= 0, and is that bin-centre rotation
    q = back[:, 3:7].double().numpy()
    assert np.allclose(np.linalg.norm(q, axis=1), 1, atol=1e-5) and (q[:, 3] >= 0).all()
    r_bin = Rotation.from_euler("xyz", e_bin, degrees=True)
    assert (r_bin.inv() * Rotation.from_quat(q)).magnitude().max() < 1e-4
    assert ((Rotation.from_quat(action[:, 3:7].double().numpy()).inv() * Rotation.from_quat(q)).magnitude()
            <= np.radians(3 * 2.5) + 1e-6).all()
    assert torch.equal(back[:, 7:], action[:, 7:])


def test_flat_index_is_raster():
    codec = ActionCodec(schema.WORKSPACE_BOUNDS, 100)
    tg = codec.encode(random_actions(20, schema.WORKSPACE_BOUNDS))
    v = tg.voxel
    assert torch.equal(tg.flat_index, (v[:, 0] * 100 + v[:, 1]) * 100 + v[:, 2])


def test_errors_name_the_problem():
    codec = ActionCodec(schema.WORKSPACE_BOUNDS, 100)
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
