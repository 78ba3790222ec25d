"""Camera geometry: depth maps to world points, and the few rotation helpers the policy needs.

Conventions (shared with the recorder through schema.py):
- intrinsics K are OpenCV pinhole: x = (u - cx) * z / fx, y = (v - cy) * z / fy, with u the column index and
  v the row index of the pixel (no +0.5 offset, which matches robosuite's K with c = (W/2, H/2));
- extrinsics are camera-to-world 4x4 in OpenCV camera axes (x right, y down, z forward);
- quaternions are xyzw (scipy's order), depth is in metres.
"""

from __future__ import annotations

import torch
from torch import Tensor

from lerobot_peract3d import schema


def as_matrices(x, n: int, name: str, batch_size: int | None = None) -> Tensor:
    """(B, n*n), (B, n, n), (n*n,) or (n, n) -> (B, n, n) float32, naming the argument in the error. A single
    matrix is shared by a batch of `batch_size`; other counts must equal it."""
    x = torch.as_tensor(x, dtype=torch.float32)
    if x.dim() in (1, 2) and x.shape[-1] == n * n:
        x = x.reshape(-1, n, n)
    elif x.dim() in (2, 3) and x.shape[-2:] == (n, n):
        x = x.reshape(-1, n, n)
    else:
        raise ValueError(f"{name} must be ({n * n},) or ({n}, {n}) per sample; got shape {tuple(x.shape)}")
    if batch_size is not None:
        if x.shape[0] == 1 and batch_size > 1:
            x = x.expand(batch_size, n, n)
        if x.shape[0] != batch_size:
            raise ValueError(f"{name} has {x.shape[0]} matrices for a batch of {batch_size}")
    return x


def depth_to_world_points(depth: Tensor, intrinsics: Tensor, cam_to_world: Tensor) -> Tensor:
    """Back-project every pixel of a depth map into world coordinates.

    depth (B, 1, H, W) metres; intrinsics (B, 3, 3) or (B, 9); cam_to_world (B, 4, 4) or (B, 16).
    Returns points (B, H*W, 3), row-major over pixels (index = v * W + u). Invalid depths give meaningless
    points: pair this with `valid_depth_mask`.
    """
    if depth.dim() != 4 or depth.shape[1] != 1:
        raise ValueError(f"depth must be (B, 1, H, W); got shape {tuple(depth.shape)}")
    b, _, h, w = depth.shape
    k = as_matrices(intrinsics, 3, "intrinsics", b).to(depth.device, depth.dtype)  # (B, 3, 3)
    t = as_matrices(cam_to_world, 4, "cam_to_world", b).to(depth.device, depth.dtype)  # (B, 4, 4)
    v, u = torch.meshgrid(torch.arange(h, device=depth.device, dtype=depth.dtype),
                          torch.arange(w, device=depth.device, dtype=depth.dtype), indexing="ij")  # (H, W)
    pix = torch.stack([u, v, torch.ones_like(u)], -1).reshape(1, h * w, 3)  # (1, HW, 3) homogeneous pixels
    # ray of each pixel in world axes at unit depth: R K^-1 [u, v, 1]; then point = t + z * ray
    rays = pix @ (t[:, :3, :3] @ torch.linalg.inv(k)).transpose(1, 2)  # (B, HW, 3)
    return torch.addcmul(t[:, None, :3, 3], rays, depth.reshape(b, h * w, 1))  # (B, HW, 3) world frame


def check_calibration(intrinsics: Tensor, cam_to_world: Tensor, height: int, width: int, intrinsics_key: str,
                      extrinsics_key: str) -> None:
    """Refuse calibration that would back-project to garbage, naming the key: non-finite values, a singular or
    non-pinhole K, a principal point outside the image's central half (K made for another image size), or a
    camera-to-world matrix that is not a rigid transform. intrinsics (B, 3, 3), cam_to_world (B, 4, 4)."""
    for key, m in ((intrinsics_key, intrinsics), (extrinsics_key, cam_to_world)):
        if not torch.isfinite(m).all():
            raise ValueError(f"{key} holds non-finite values (NaN or inf)")
    fx, fy, cx, cy = intrinsics[:, 0, 0], intrinsics[:, 1, 1], intrinsics[:, 0, 2], intrinsics[:, 1, 2]
    bottom = intrinsics[:, 2] - torch.tensor([0.0, 0.0, 1.0], device=intrinsics.device, dtype=intrinsics.dtype)
    if (fx <= 0).any() or (fy <= 0).any() or bottom.abs().amax() > 1e-6:
        raise ValueError(f"{intrinsics_key} is not a pinhole K [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0 "
                         f"(singular or corrupt); got {intrinsics[0].tolist()}")
    if ((cx < width / 4) | (cx > 3 * width / 4) | (cy < height / 4) | (cy > 3 * height / 4)).any():
        raise ValueError(f"{intrinsics_key} has its principal point at (cx, cy) = ({float(cx[0]):g}, {float(cy[0]):g}), "
                         f"outside the central half of the {width}x{height} image: the intrinsics belong to another "
                         f"image size (rescale K with the image)")
    rot = cam_to_world[:, :3, :3]
    eye = torch.eye(3, device=rot.device, dtype=rot.dtype)
    last = cam_to_world[:, 3] - torch.tensor([0.0, 0.0, 0.0, 1.0], device=rot.device, dtype=rot.dtype)
    if ((rot.transpose(1, 2) @ rot - eye).abs().amax() > 1e-3 or (torch.linalg.det(rot) < 0).any()
            or last.abs().amax() > 1e-6):
        raise ValueError(f"{extrinsics_key} is not a rigid camera-to-world transform (orthonormal rotation, last row "
                         f"[0, 0, 0, 1]); got {cam_to_world[0].tolist()}")


def valid_depth_mask(depth: Tensor, max_depth: float = schema.MAX_DEPTH_M) -> Tensor:
    """True where a depth value is a real return: finite, > 0 and < max_depth (any shape in, same shape out)."""
    return torch.isfinite(depth) & (depth > 0) & (depth < max_depth)


def quat_multiply(q1: Tensor, q2: Tensor) -> Tensor:
    """Hamilton product q1 * q2 of xyzw quaternions (..., 4): rotate by q2, then by q1."""
    x1, y1, z1, w1 = q1.unbind(-1)
    x2, y2, z2, w2 = q2.unbind(-1)
    return torch.stack([
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
    ], dim=-1)


def yaw_quaternion(yaw: Tensor) -> Tensor:
    """xyzw quaternion (..., 4) of a rotation by `yaw` radians about world z."""
    half = yaw * 0.5
    zero = torch.zeros_like(yaw)
    return torch.stack([zero, zero, torch.sin(half), torch.cos(half)], dim=-1)


def yaw_matrix(yaw: Tensor) -> Tensor:
    """3x3 rotation matrices (..., 3, 3) about world z."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    zero, one = torch.zeros_like(yaw), torch.ones_like(yaw)
    return torch.stack([c, -s, zero, s, c, zero, zero, zero, one], dim=-1).reshape(*yaw.shape, 3, 3)
