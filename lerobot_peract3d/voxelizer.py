"""Point clouds to PerAct's voxel grid, stored sparsely in patch-major order.

PerAct fuses every camera's points into a 100^3 grid whose voxels carry 10 features: mean xyz of the points
(world metres), mean RGB in [-1, 1], occupancy, and the voxel's normalized index coordinates in (-1, 1).
The network then cuts the grid into 5^3 patches. Two choices keep this cheap on a CPU:

- voxel ids are *patch-major* (id = patch * p^3 + offset inside the patch), so a (B, P^3, p^3) view of any
  per-voxel tensor is already the patch layout: no 100^3 permute is ever done;
- only occupied patches are materialized (~11% of them on real RLBench scenes); the dense 10-channel grid
  exists only on request (`VoxelBatch.dense`, for tests and pictures);
- the occupied patches store 7 of the 10 channels: the index coordinates are a function of the patch id
  (`voxel_coordinates`), so the network applies their term of the patch embedding in closed form
  (`PerAct3DNetwork.embed_patches`) instead of reading 3 more floats per voxel.

The scatter-mean is a scatter-add of features and counts into the occupied patches, then a divide.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


NUM_FEATURES = 10  # mean xyz (3), mean rgb (3), occupancy (1), normalized index coords (3)
STORED_FEATURES = 7  # the first 7, stored per voxel of the occupied patches; the coordinates follow from patch_id
XYZ_CHANNELS, RGB_CHANNELS, OCCUPANCY_CHANNEL = slice(0, 3), slice(3, 6), 6
CONTENT_CHANNELS = slice(3, 7)  # RGB + occupancy: what a voxel holds, without where it is
CONTENT_FEATURES = 4


def raster_to_patch_major(ijk: Tensor, grid: int, patch: int) -> Tensor:
    """Voxel index triples (..., 3) -> patch-major flat ids (...)."""
    n = grid // patch
    p, w = ijk // patch, ijk % patch
    return ((p[..., 0] * n + p[..., 1]) * n + p[..., 2]) * patch**3 + (w[..., 0] * patch + w[..., 1]) * patch + w[..., 2]


def patch_major_to_ijk(ids: Tensor, grid: int, patch: int) -> Tensor:
    """Patch-major flat ids (...) -> voxel index triples (..., 3)."""
    n = grid // patch
    pid, off = ids // patch**3, ids % patch**3
    p = torch.stack([pid // (n * n), (pid // n) % n, pid % n], dim=-1)
    w = torch.stack([off // (patch * patch), (off // patch) % patch, off % patch], dim=-1)
    return p * patch + w


def patch_major_to_raster(x: Tensor, grid: int, patch: int) -> Tensor:
    """Per-voxel values (B, G^3, ...) in patch-major order -> (B, G, G, G, ...) in raster (i, j, k) = (x, y, z)."""
    ijk = patch_major_to_ijk(torch.arange(grid**3, device=x.device), grid, patch)  # (G^3, 3)
    out = torch.empty_like(x)
    out[:, (ijk[:, 0] * grid + ijk[:, 1]) * grid + ijk[:, 2]] = x
    return out.reshape(x.shape[0], grid, grid, grid, *x.shape[2:])


@dataclass
class VoxelBatch:
    """A batch of voxelized scenes. V = occupied patches over the whole batch, rows sorted by (sample, patch)."""

    batch_size: int
    grid: int
    patch: int
    patch_sample: Tensor  # (V,) long
    patch_id: Tensor  # (V,) long, in [0, (grid/patch)^3)
    patch_features: Tensor  # (V, patch^3, 7): PerAct's features but the index coordinates, per voxel of each patch
    voxel_occupied: Tensor  # (V, patch^3) bool: which voxels of each occupied patch hold points
    voxel_count: Tensor  # (V, patch^3) float: points per voxel
    patch_occupied: Tensor  # (B, P^3) bool

    @property
    def num_patches(self) -> int:
        return (self.grid // self.patch) ** 3

    @property
    def voxel_rgb(self) -> Tensor:
        """(V, patch^3, 3) mean RGB in [-1, 1] (0 for empty voxels)."""
        return self.patch_features[..., RGB_CHANNELS]

    @property
    def occupancy(self) -> Tensor:
        """(B, P^3, patch^3) bool occupancy of every voxel (dense; for tests and statistics)."""
        out = torch.zeros(self.batch_size * self.num_patches, self.patch**3, dtype=torch.bool,
                          device=self.voxel_occupied.device)
        out[self.patch_sample * self.num_patches + self.patch_id] = self.voxel_occupied
        return out.reshape(self.batch_size, self.num_patches, self.patch**3)

    def with_every_patch(self) -> "VoxelBatch":
        """The same batch with a row for every patch of every sample (B * P^3 rows, empty ones zero), for decoding
        the whole grid (PerAct3DPolicy.reconstruct); `patch_occupied` still tells the occupied rows apart."""
        b, n = self.batch_size, self.num_patches
        dev = self.patch_features.device
        rows = self.patch_sample * n + self.patch_id  # (V,) rows of the occupied patches among all B * P^3

        def spread(x: Tensor) -> Tensor:
            out = x.new_zeros(b * n, *x.shape[1:])
            out[rows] = x
            return out

        return VoxelBatch(batch_size=b, grid=self.grid, patch=self.patch,
                          patch_sample=torch.arange(b, device=dev).repeat_interleave(n),
                          patch_id=torch.arange(n, device=dev).repeat(b), patch_features=spread(self.patch_features),
                          voxel_occupied=spread(self.voxel_occupied), voxel_count=spread(self.voxel_count),
                          patch_occupied=self.patch_occupied)

    def dense(self) -> Tensor:
        """The full grid (B, 10, G, G, G) in raster (i, j, k) = (x, y, z) order. Expensive: tests/pictures only."""
        g, p, b = self.grid, self.patch, self.batch_size
        dev = self.patch_features.device
        pm = torch.arange(g**3, device=dev)
        flat = torch.zeros(b, g**3, NUM_FEATURES, device=dev)  # (B, G^3 patch-major, 10)
        # every voxel carries its index coordinates, empty ones too, as in PerAct
        flat[..., STORED_FEATURES:] = _normalized_coords(patch_major_to_ijk(pm, g, p), g)
        flat = flat.reshape(b * self.num_patches, p**3, NUM_FEATURES)
        flat[self.patch_sample * self.num_patches + self.patch_id, :, :STORED_FEATURES] = self.patch_features
        flat = flat.reshape(b, g**3, NUM_FEATURES)
        raster = patch_major_to_ijk(pm, g, p)  # (G^3, 3)
        out = torch.empty_like(flat)
        out[:, (raster[:, 0] * g + raster[:, 1]) * g + raster[:, 2]] = flat
        return out.permute(0, 2, 1).reshape(b, NUM_FEATURES, g, g, g)


def _normalized_coords(ijk: Tensor, grid: int) -> Tensor:
    """Voxel index -> coordinate of its centre in (-1, 1)."""
    return (ijk.float() + 0.5) * (2.0 / grid) - 1.0


def voxel_coordinates(grid: int, patch: int) -> tuple[Tensor, Tensor]:
    """PerAct's index coordinates, split so that coords[patch_id, offset] = in_patch[offset] + patch_shift[patch_id]:
    in_patch (p^3, 3) are the coordinates of patch 0's voxels, patch_shift (P^3, 3) each patch's displacement."""
    n = grid // patch
    r = torch.arange(patch)
    offsets = torch.stack(torch.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)  # (p^3, 3)
    corners = patch_major_to_ijk(torch.arange(n**3) * patch**3, grid, patch)  # (P^3, 3) first voxel of each patch
    return _normalized_coords(offsets, grid), corners.float() * (2.0 / grid)


class Voxelizer:
    """Scatter-mean voxelization of batched point clouds on their own device.

    Points outside `bounds` (x_min, y_min, z_min, x_max, y_max, z_max) or flagged invalid are dropped.
    Two passes and no sort, over the kept points only (compacted in their batch order, so every voxel's sum
    adds the same points in the same order): (1) mark the occupied patches of the batch (a bool scatter over
    B * P^3 bins), (2) index-add every point's [xyz, rgb, 1] into a compact (V * p^3) table of just those
    patches, then divide the voxels that hold points by their counts.
    """

    def __init__(self, bounds, grid: int, patch: int):
        if grid % patch:
            raise ValueError(f"grid size {grid} must be a multiple of patch size {patch}")
        if len(bounds) != 6 or any(bounds[i + 3] <= bounds[i] for i in range(3)):
            raise ValueError(f"bounds must be (x_min, y_min, z_min, x_max, y_max, z_max); got {bounds}")
        self.bounds = tuple(float(x) for x in bounds)
        self.grid, self.patch = grid, patch

    def voxel_edge_m(self) -> Tensor:
        """(3,) edge length of a voxel per axis, metres."""
        lo, hi = torch.tensor(self.bounds[:3]), torch.tensor(self.bounds[3:])
        return (hi - lo) / self.grid

    def drop_unreachable(self, points: Tensor, rgb: Tensor, valid: Tensor, margin_m: float) -> tuple[Tensor, Tensor, Tensor]:
        """points (B, N, 3), rgb (B, N, 3), valid (B, N) -> the same with only the valid points within `margin_m`
        (plus one voxel) of the bounds, (B, M, ...) in their order, padded with invalid rows: what any copy of
        the scene shifted by at most `margin_m` per axis can keep, so its voxel grid is unchanged."""
        pad = margin_m + float(self.voxel_edge_m().max())
        lo = torch.tensor(self.bounds[:3], device=points.device, dtype=points.dtype) - pad
        hi = torch.tensor(self.bounds[3:], device=points.device, dtype=points.dtype) + pad
        keep = valid & ((points >= lo) & (points < hi)).all(-1)  # (B, N)
        if points.shape[0] == 1:
            rows = keep[0].nonzero().flatten()  # (M,)
            return points[:, rows], rgb[:, rows], keep[:, rows]
        order = torch.argsort((~keep).to(torch.uint8), dim=1, stable=True)[:, :int(keep.sum(1).max())]  # (B, M)
        return (points.gather(1, order[..., None].expand(-1, -1, 3)), rgb.gather(1, order[..., None].expand(-1, -1, 3)),
                keep.gather(1, order))

    def __call__(self, points: Tensor, rgb: Tensor, valid: Tensor | None = None) -> VoxelBatch:
        """points (B, N, 3) world metres, rgb (B, N, 3) in [-1, 1], valid (B, N) bool -> VoxelBatch."""
        b, n, _ = points.shape
        dev, dt = points.device, points.dtype
        g, p = self.grid, self.patch
        m = g // p  # patches per axis
        npatch, p3 = m**3, p**3
        lo = torch.tensor(self.bounds[:3], device=dev, dtype=dt)
        hi = torch.tensor(self.bounds[3:], device=dev, dtype=dt)
        inv = g / (hi - lo)
        ijk_f = torch.floor(torch.addcmul(-lo * inv, points, inv))  # (B, N, 3) voxel index as float
        keep = ((ijk_f >= 0) & (ijk_f < g)).all(-1)  # (B, N); NaN fails both tests
        if valid is not None:
            keep &= valid
        kept = keep.flatten().nonzero().flatten()  # (M,) kept points in batch order: the sums' order is unchanged
        ijk_f = ijk_f.reshape(-1, 3).index_select(0, kept)  # (M, 3)
        # float arithmetic on exact small integers (< 2^24) is much cheaper than int64 division on a CPU
        pf = torch.floor(ijk_f / p)  # (M, 3) patch coordinates
        patch = pf @ torch.tensor([m * m, m, 1.0], device=dev, dtype=dt)  # (M,) patch id
        offset = (ijk_f - pf * p) @ torch.tensor([p * p, p, 1.0], device=dev, dtype=dt)  # (M,) voxel in patch
        sample = torch.div(kept, n, rounding_mode="floor")  # (M,)
        gpatch = sample * npatch + patch.long()  # (M,) batch-flat patch id
        occupied = torch.zeros(b * npatch, dtype=torch.bool, device=dev)
        occupied[gpatch] = True
        patch_u = occupied.nonzero().flatten()  # (V,) sorted batch-flat patch ids
        v = patch_u.numel()
        row_of = torch.cumsum(occupied, 0) - 1  # (B*P^3,) row of each occupied patch
        cell = row_of[gpatch] * p3 + offset.long()  # (M,) compact table row
        src = torch.cat([points.reshape(-1, 3).index_select(0, kept), rgb.to(dt).reshape(-1, 3).index_select(0, kept),
                         torch.ones(kept.numel(), 1, device=dev, dtype=dt)], -1)  # (M, 7)
        acc = torch.zeros(v * p3, STORED_FEATURES, device=dev, dtype=dt).index_add_(0, cell, src)
        features = acc.reshape(v, p3, STORED_FEATURES)  # (V, p^3, 7) sums of [xyz, rgb] and counts
        count = features[..., OCCUPANCY_CHANNEL].clone()  # (V, p^3)
        occ = count > 0
        pid = patch_u % npatch
        # mean [xyz, rgb] at the filled voxels, and count / count = 1 is their occupancy; empty voxels stay 0
        flat = features.view(-1, STORED_FEATURES)
        filled = occ.flatten().nonzero().flatten()  # (F,) voxels holding points; the others stay all zero
        flat.index_copy_(0, filled, flat.index_select(0, filled).div_(count.flatten().index_select(0, filled)[:, None]))
        return VoxelBatch(
            batch_size=b, grid=g, patch=p, patch_sample=patch_u // npatch, patch_id=pid,
            patch_features=features, voxel_occupied=occ, voxel_count=count,
            patch_occupied=occupied.reshape(b, npatch),
        )
