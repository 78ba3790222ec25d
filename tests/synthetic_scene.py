"""A synthetic RGB-D scene for the policy tests and the speed benchmark without a dataset: a table plane and a
box, ray-cast analytically into the schema's four cameras (OpenCV axes, robosuite-style K). Pure numpy,
deterministic."""

from __future__ import annotations

import numpy as np

from lerobot_peract3d import schema

TABLE_Z = 0.8
EYES = {"front": (1.4, 0.0, 1.5), "left_shoulder": (0.3, 0.9, 1.6),
        "right_shoulder": (0.3, -0.9, 1.6), "wrist": (0.2, 0.05, 1.6)}
TARGET = (0.15, 0.0, 0.95)


def look_at(eye, target) -> np.ndarray:
    """Camera-to-world 4x4, OpenCV axes (x right, y down, z forward)."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    f = target - eye
    f /= np.linalg.norm(f)
    up = np.array([0.0, 0.0, 1.0]) if abs(f[2]) < 0.99 else np.array([1.0, 0.0, 0.0])
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    t = np.eye(4)
    t[:3, :3] = np.stack([r, d, f], 1)
    t[:3, 3] = eye
    return t


def intrinsics(h=schema.IMAGE_HEIGHT, w=schema.IMAGE_WIDTH, fovy_deg=60.0) -> np.ndarray:
    f = 0.5 * h / np.tan(np.radians(fovy_deg) / 2)
    return np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]])


def render(cam: str, box_centre, box_half, box_rgb=(200, 40, 40), h=schema.IMAGE_HEIGHT, w=schema.IMAGE_WIDTH,
           eye=None):
    """-> rgb uint8 (H, W, 3), depth float32 (H, W, 1) metres (0 = no return), K (3, 3), cam_to_world (4, 4).
    The camera looks at TARGET from `eye` (default EYES[cam])."""
    k, t = intrinsics(h, w), look_at(EYES[cam] if eye is None else eye, TARGET)
    v, u = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    dc = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u, float)], -1)  # z = 1
    dw = dc @ t[:3, :3].T
    o = t[:3, 3]
    depth = np.full((h, w), np.inf)
    rgb = np.zeros((h, w, 3), np.uint8)
    with np.errstate(divide="ignore", invalid="ignore"):
        tz = (TABLE_Z - o[2]) / dw[..., 2]
        hit = tz > 0
        depth[hit] = tz[hit]
        rgb[hit] = (120, 120, 120)
        lo, hi = np.asarray(box_centre) - box_half, np.asarray(box_centre) + box_half
        t1, t2 = (lo - o) / dw, (hi - o) / dw
        tn, tf = np.minimum(t1, t2).max(-1), np.maximum(t1, t2).min(-1)
        bhit = (tf >= tn) & (tn > 0) & (tn < depth)
    depth[bhit] = tn[bhit]
    rgb[bhit] = box_rgb
    depth[~np.isfinite(depth)] = 0.0
    return rgb, depth[..., None].astype(np.float32), k, t


def frame(box_centre=(0.2, 0.05, 0.9), box_half=0.08, drawer="top", seed=0, cameras: dict | None = None) -> dict:
    """One dataset frame with schema keys (numpy, LeRobot's HWC image layout) plus 'task'. `cameras` maps a
    camera name to (eye, (height, width)); default the schema's four at EYES, 128x128."""
    rng = np.random.default_rng(seed)
    out = {}
    if cameras is None:
        cameras = {cam: (EYES[cam], (schema.IMAGE_HEIGHT, schema.IMAGE_WIDTH)) for cam in schema.CAMERAS}
    for cam, (eye, (h, w)) in cameras.items():
        rgb, depth, k, t = render(cam, box_centre, box_half, h=h, w=w, eye=eye)
        out[schema.rgb_key(cam)] = rgb
        out[schema.depth_key(cam)] = depth
        out[schema.intrinsics_key(cam)] = k.astype(np.float32).reshape(9)
        out[schema.extrinsics_key(cam)] = t.astype(np.float32).reshape(16)
    state = np.zeros(schema.STATE_DIM, np.float32)
    state[schema.STATE_SLICES["eef_pos"]] = (0.0, 0.0, 1.3)
    state[schema.STATE_SLICES["eef_quat"]] = (1.0, 0.0, 0.0, 0.0)
    state[schema.STATE_SLICES["gripper_open"]] = 1.0
    state[schema.STATE_SLICES["fingers"]] = (0.04, -0.04)
    state[schema.STATE_SLICES["time"]] = -1.0
    out[schema.STATE_KEY] = state
    pos = np.asarray(box_centre) + (0.0, 0.0, box_half + 0.02) + rng.uniform(-0.01, 0.01, 3)
    quat = np.array([1.0, 0.0, 0.0, 0.0])
    out[schema.ACTION_KEY] = np.concatenate([pos, quat, [0.0, 1.0]]).astype(np.float32)
    out[schema.IS_KEYFRAME_KEY] = np.array([0], np.int64)
    out[schema.NEXT_KEYFRAME_KEY] = np.array([1], np.int64)
    out[schema.CONTROLLER_KEY] = np.zeros(len(schema.CONTROLLER_NAMES), np.float32)
    out[schema.SIM_TIME_KEY] = np.zeros(1, np.float32)
    out[schema.EPISODE_SEED_KEY] = np.array([seed], np.int64)
    out[schema.EPISODE_CONDITION_KEY] = np.array([0], np.int64)
    out[schema.EPISODE_DRAWER_KEY] = np.array([schema.DRAWERS.index(drawer)], np.int64)
    out["task"] = schema.instruction(drawer)
    return out


def to_policy_batch(frames: list[dict]) -> dict:
    """Stack frames into a batch as LeRobot's DataLoader + processors deliver it (CHW float images)."""
    import torch

    batch = {}
    for key in frames[0]:
        if key == "task":
            batch[key] = [f[key] for f in frames]
            continue
        x = torch.from_numpy(np.stack([f[key] for f in frames]))
        if key.startswith("observation.images."):
            x = x.permute(0, 3, 1, 2).float()
            if not key.endswith("_depth"):
                x = x / 255.0
        batch[key] = x
    return batch
