"""Voxelizer and back-projection against naive references."""

import math

import numpy as np
import pytest
import torch

from lerobot_peract3d import schema
from lerobot_peract3d.geometry import depth_to_world_points, valid_depth_mask
from lerobot_peract3d.voxelizer import NUM_FEATURES, STORED_FEATURES, Voxelizer, patch_major_to_ijk, raster_to_patch_major

BOUNDS = (-0.5, -0.2, 0.5, 0.5, 0.8, 1.5)


def naive_grid(points, rgb, valid, bounds, g):
    """Per-point python loop: (B, 10, g, g, g) mean xyz, mean rgb, occupancy, index coords."""
    b = points.shape[0]
    out = np.zeros((b, NUM_FEATURES, g, g, g))
    idx = (np.arange(g) + 0.5) * 2.0 / g - 1.0
    out[:, 7] = idx[:, None, None]
    out[:, 8] = idx[None, :, None]
    out[:, 9] = idx[None, None, :]
    lo, hi = np.array(bounds[:3]), np.array(bounds[3:])
    sums, counts = {}, {}
    for s in range(b):
        for n in range(points.shape[1]):
            p = points[s, n]
            if not valid[s, n] or not np.all(np.isfinite(p)):
                continue
            ijk = np.floor((p - lo) / ((hi - lo) / g)).astype(int)
            if np.any(ijk < 0) or np.any(ijk >= g):
                continue
            key = (s, *ijk)
            sums[key] = sums.get(key, 0) + np.concatenate([p, rgb[s, n]])
            counts[key] = counts.get(key, 0) + 1
    for (s, i, j, k), tot in sums.items():
        out[s, :6, i, j, k] = tot / counts[(s, i, j, k)]
        out[s, 6, i, j, k] = 1.0
    return out, sum(counts.values())


def random_cloud(b, n, g, bounds, seed):
    """Points at voxel centres +-0.4 voxel (no boundary ties), some far outside, some invalid or NaN."""
    rng = np.random.default_rng(seed)
    lo, hi = np.array(bounds[:3]), np.array(bounds[3:])
    res = (hi - lo) / g
    ijk = rng.integers(0, g, size=(b, n, 3))
    ijk[:, : n // 3] = rng.integers(0, 3, size=(b, n // 3, 3))  # crowd a few voxels: real means
    pts = lo + (ijk + 0.5 + rng.uniform(-0.4, 0.4, size=(b, n, 3))) * res
    out = rng.random((b, n)) < 0.15
    pts[out] = lo + rng.choice([-1.0, 1.0], size=(out.sum(), 3)) * rng.uniform(1.1, 2.0, (out.sum(), 3)) * (hi - lo)
    pts[0, 5] = np.nan
    valid = rng.random((b, n)) > 0.1
    rgb = rng.uniform(-1, 1, size=(b, n, 3))
    return pts.astype(np.float32), rgb.astype(np.float32), valid


@pytest.mark.parametrize("g,p", [(10, 5), (20, 5), (12, 4)])
def test_voxelizer_matches_naive_loop(g, p):
    pts, rgb, valid = random_cloud(3, 400, g, BOUNDS, seed=g + p)
    vox = Voxelizer(BOUNDS, g, p)(torch.from_numpy(pts), torch.from_numpy(rgb), torch.from_numpy(valid))
    ref, n_kept = naive_grid(pts.astype(np.float64), rgb.astype(np.float64), valid, BOUNDS, g)
    np.testing.assert_allclose(vox.dense().numpy(), ref, atol=1e-5)
    # the targets agree with the grid
    dense_occ = vox.occupancy.reshape(3, -1)  # patch-major
    ijk = patch_major_to_ijk(torch.arange(g**3), g, p)
    np.testing.assert_array_equal(dense_occ[:, :].numpy(), ref[:, 6][:, ijk[:, 0], ijk[:, 1], ijk[:, 2]] > 0)
    assert vox.patch_occupied.sum() == vox.patch_id.numel()
    assert int(vox.voxel_count.sum()) == n_kept  # every kept point counted once, dropped ones never


@pytest.mark.parametrize("b", [1, 3])
def test_dropping_unreachable_points_leaves_every_shifted_grid_unchanged(b):
    g, p = 20, 5
    vox = Voxelizer(BOUNDS, g, p)
    pts, rgb, valid = (torch.from_numpy(x) for x in random_cloud(b, 600, g, BOUNDS, seed=b))
    # points just outside the bounds, which a shift can bring in
    pts[:, :40] = torch.tensor(BOUNDS[:3]) - 0.02 * torch.rand(b, 40, 3)
    margin = float(vox.voxel_edge_m().max()) * p / 2
    kept_pts, kept_rgb, kept_valid = vox.drop_unreachable(pts, rgb, valid, margin)
    assert kept_pts.shape[1] < pts.shape[1] and kept_valid.sum() < valid.sum()
    for shift in (torch.zeros(3), torch.full((3,), margin), torch.full((3,), -margin), torch.tensor([margin, -margin, 0])):
        before, after = vox(pts + shift, rgb, valid), vox(kept_pts + shift, kept_rgb, kept_valid)
        for name in ("patch_sample", "patch_id", "patch_features", "voxel_count", "patch_occupied"):
            assert torch.equal(getattr(before, name), getattr(after, name)), name


def test_voxelizer_empty_and_all_dropped():
    vox = Voxelizer(BOUNDS, 10, 5)(torch.full((2, 50, 3), 9.0), torch.zeros(2, 50, 3))
    assert vox.patch_id.numel() == 0 and vox.patch_features.shape == (0, 125, STORED_FEATURES)
    assert not vox.occupancy.any()
    dense = vox.dense()
    assert dense.shape == (2, NUM_FEATURES, 10, 10, 10) and dense[:, :7].abs().sum() == 0


def test_patch_major_round_trip():
    g, p = 20, 5
    ijk = torch.stack(torch.meshgrid(*(torch.arange(g),) * 3, indexing="ij"), -1).reshape(-1, 3)
    pm = raster_to_patch_major(ijk, g, p)
    assert torch.equal(pm.sort().values, torch.arange(g**3))  # a permutation
    assert torch.equal(patch_major_to_ijk(pm, g, p), ijk)
    first_patch = patch_major_to_ijk(torch.arange(p**3), g, p)  # ids 0..p^3-1 are the voxels of patch 0
    assert (first_patch < p).all() and len({tuple(x) for x in first_patch.tolist()}) == p**3


def test_back_projection_of_a_plane():
    """A camera 1 m above the plane z = 0.8, tilted 30 deg: every pixel must land on the plane."""
    h, w, f = 32, 48, 40.0
    k = torch.tensor([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]])
    tilt = math.radians(30)
    # OpenCV camera looking down (z_cam -> -z_world), tilted about x_cam
    r_down = torch.tensor([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]])
    r_tilt = torch.tensor([[1.0, 0, 0], [0, math.cos(tilt), -math.sin(tilt)], [0, math.sin(tilt), math.cos(tilt)]])
    t = torch.eye(4)
    t[:3, :3] = r_down @ r_tilt
    t[:3, 3] = torch.tensor([0.1, 0.2, 1.8])
    v, u = torch.meshgrid(torch.arange(h).float(), torch.arange(w).float(), indexing="ij")
    ray_cam = torch.stack([(u - w / 2) / f, (v - h / 2) / f, torch.ones_like(u)], -1)  # z = 1
    ray_world = ray_cam @ t[:3, :3].T
    depth = (0.8 - 1.8) / ray_world[..., 2]  # z_cam such that the point hits z = 0.8
    pts = depth_to_world_points(depth[None, None], k.reshape(1, 9), t.reshape(1, 16))
    assert pts.shape == (1, h * w, 3)
    torch.testing.assert_close(pts[0, :, 2], torch.full((h * w,), 0.8), atol=1e-5, rtol=0)
    # the principal point (u, v) = (cx, cy) lies on the optical axis
    centre = pts[0, (h // 2) * w + w // 2]
    axis = t[:3, 2]
    expected = t[:3, 3] + axis * depth[h // 2, w // 2]
    torch.testing.assert_close(centre, expected, atol=1e-5, rtol=0)
    # a pixel to the right (u > cx) moves along the camera's +x axis
    right = pts[0, (h // 2) * w + w // 2 + 1] - centre
    assert torch.dot(right, t[:3, 0]) > 0


def test_valid_depth_mask():
    d = torch.tensor([float("nan"), float("inf"), -1.0, 0.0, 0.5, schema.MAX_DEPTH_M, 2.9])
    assert valid_depth_mask(d).tolist() == [False, False, False, False, True, False, True]


def test_bad_config():
    with pytest.raises(ValueError, match="multiple of patch"):
        Voxelizer(BOUNDS, 12, 5)
    with pytest.raises(ValueError, match="bounds"):
        Voxelizer((0, 0, 0, -1, 1, 1), 10, 5)
