"""SE(3) augmentation: points and action move together, within the stated ranges, and stay on the grid."""

import math
from dataclasses import replace

import pytest
import torch
from scipy.spatial.transform import Rotation

from lerobot_peract3d import schema
from lerobot_peract3d.augmentation import AugmentationParams, color_augment, finger_augment, se3_augment
from lerobot_peract3d.configuration_peract3d import PerAct3DConfig
from lerobot_peract3d.schema import FINGER_SCALE

PERACT = AugmentationParams.from_policy_config(PerAct3DConfig(device="cpu"))  # PerAct's ranges


def test_points_and_action_move_rigidly_together():
    g = torch.Generator().manual_seed(0)
    b = 64
    action = torch.zeros(b, schema.ACTION_DIM)
    action[:, :3] = torch.tensor([0.15, 0.0, 1.2]) + (torch.rand(b, 3, generator=g) - 0.5) * 0.3
    action[:, 3:7] = torch.from_numpy(Rotation.random(b, random_state=0).as_quat()).float()
    points = action[:, None, :3] + torch.randn(b, 100, 3, generator=g) * 0.2
    new_points, new_action = se3_augment(points, action, schema.WORKSPACE_BOUNDS, PERACT, generator=g)
    t = new_action[:, :3] - action[:, :3]
    assert (t.abs() <= 0.125 + 1e-6).all() and t.abs().max() > 0.05
    # distances to the keyframe position are preserved, and the yaw is a multiple of 5 deg within +-45
    d0 = (points - action[:, None, :3]).norm(dim=-1)
    d1 = (new_points - new_action[:, None, :3]).norm(dim=-1)
    torch.testing.assert_close(d0, d1, atol=1e-5, rtol=0)
    delta = Rotation.from_quat(new_action[:, 3:7].double().numpy()) * Rotation.from_quat(action[:, 3:7].double().numpy()).inv()
    rotvec = delta.as_rotvec()
    assert abs(rotvec[:, :2]).max() < 1e-5  # about world z only
    yaw_deg = torch.from_numpy(rotvec[:, 2]) * 180 / math.pi
    assert (yaw_deg.abs() <= 45 + 1e-4).all() and ((yaw_deg / 5 - (yaw_deg / 5).round()).abs() < 1e-3).all()
    assert len(set((yaw_deg / 5).round().int().tolist())) > 5
    # the same yaw rotates the points about the keyframe position
    rz = torch.from_numpy(delta.as_matrix()).float()
    expected = (points - action[:, None, :3]) @ rz.transpose(1, 2) + new_action[:, None, :3]
    torch.testing.assert_close(new_points, expected, atol=1e-5, rtol=0)
    lo, hi = torch.tensor(schema.WORKSPACE_BOUNDS[:3]), torch.tensor(schema.WORKSPACE_BOUNDS[3:])
    assert ((new_action[:, :3] >= lo) & (new_action[:, :3] < hi)).all()


def test_no_valid_candidate_means_no_augmentation():
    action = torch.zeros(2, schema.ACTION_DIM)
    action[:, 3:7] = torch.tensor([0.0, 0.0, 0.0, 1.0])
    action[:, :3] = torch.tensor(schema.WORKSPACE_BOUNDS[:3])  # on the corner: most shifts leave the grid
    tight = (*schema.WORKSPACE_BOUNDS[:3], *(x + 1e-3 for x in schema.WORKSPACE_BOUNDS[:3]))
    points = torch.randn(2, 10, 3)
    new_points, new_action = se3_augment(points, action, tight, replace(PERACT, max_tries=3),
                                         generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(new_points, points)
    torch.testing.assert_close(new_action, action)


COLOR = replace(PERACT, color_prob=1.0, color_cell_m=0.1, color_gain=0.5, color_shift=0.25, color_mode="gain_shift",
                color_cell_min_m=0.0)


def test_color_augment_recolours_per_cell_and_leaves_the_range():
    g = torch.Generator().manual_seed(0)
    lo = torch.tensor(schema.WORKSPACE_BOUNDS[:3])
    # 8 cells' centres, 50 points each, all with the same colour: one transform per cell
    centres = lo + 0.05 + 0.1 * torch.tensor([[i, j, k] for i in (0, 3) for j in (0, 4) for k in (1, 5)])  # (8, 3)
    points = (centres[:, None] + (torch.rand(8, 50, 3, generator=g) - 0.5) * 0.09).reshape(1, 400, 3)
    colors = torch.full((1, 400, 3), 0.0)  # mid-grey in [-1, 1]
    new = color_augment(points, colors, schema.WORKSPACE_BOUNDS, COLOR, generator=g).reshape(8, 50, 3)
    assert (new.abs() <= 1).all()
    torch.testing.assert_close(new, new[:, :1].expand_as(new))  # constant within a cell
    assert (new[:, 0, None] - new[None, :, 0]).abs().amax(-1).sum() > 1.0  # different across cells
    # from mid-grey, a channel moves by at most gain * 0.5 + shift = 0.5 in [0, 1] units (1.0 in [-1, 1])
    assert new.abs().max() <= 1.0 and new.abs().max() > 0.2


def test_color_augment_probability_zero_one_and_one_cell():
    g = torch.Generator().manual_seed(1)
    points = torch.tensor(schema.WORKSPACE_BOUNDS[:3]) + torch.rand(64, 30, 3, generator=g)
    colors = torch.rand(64, 30, 3, generator=g) * 2 - 1
    same = color_augment(points, colors, schema.WORKSPACE_BOUNDS, replace(COLOR, color_prob=0.0), generator=g)
    torch.testing.assert_close(same, colors)
    half = color_augment(points, colors, schema.WORKSPACE_BOUNDS, replace(COLOR, color_prob=0.5), generator=g)
    changed = (half != colors).flatten(1).any(1)
    assert 16 < int(changed.sum()) < 48  # about half the samples
    # one cell (color_cell_m <= 0): one transform per sample, so a uniform colour stays uniform
    grey = torch.zeros(2, 30, 3)
    one = color_augment(points[:2], grey, schema.WORKSPACE_BOUNDS, replace(COLOR, color_cell_m=0.0), generator=g)
    torch.testing.assert_close(one, one[:, :1].expand_as(one))
    a = color_augment(points, colors, schema.WORKSPACE_BOUNDS, COLOR, generator=torch.Generator().manual_seed(3))
    b = color_augment(points, colors, schema.WORKSPACE_BOUNDS, COLOR, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(a, b)  # seeded -> deterministic


RECOLOR = replace(COLOR, color_mode="recolor", color_gain=0.0)
BEIGE = (0.78, 0.72, 0.62)  # the drawer world's training body colour, in [0, 1]


def _two_colour_cells(n_samples: int, g: torch.Generator):
    """(n, 400, 3) points in 8 cells of 10 cm, each cell half beige and half dark grey, as [-1, 1] colours."""
    lo = torch.tensor(schema.WORKSPACE_BOUNDS[:3])
    centres = lo + 0.05 + 0.1 * torch.tensor([[i, j, k] for i in (0, 3) for j in (0, 4) for k in (1, 5)])  # (8, 3)
    points = (centres[:, None] + (torch.rand(n_samples, 8, 50, 3, generator=g) - 0.5) * 0.09).reshape(n_samples, 400, 3)
    c01 = torch.tensor([BEIGE, (0.25, 0.25, 0.27)]).repeat_interleave(25, 0).repeat(8, 1)  # (400, 3)
    return points, (c01 * 2 - 1).expand(n_samples, -1, -1).clone()


def test_recolor_moves_each_cells_mean_anywhere_in_the_cube_and_keeps_its_contrast():
    g = torch.Generator().manual_seed(0)
    points, colors = _two_colour_cells(64, g)
    new = color_augment(points, colors, schema.WORKSPACE_BOUNDS, RECOLOR, generator=g)
    old01, new01 = ((colors + 1) / 2).reshape(64, 8, 50, 3), ((new + 1) / 2).reshape(64, 8, 50, 3)
    # gain 0: inside a cell the colours keep their differences wherever no channel was clamped
    unclamped = ((new01 > 0) & (new01 < 1)).all(-1).all(-1)  # (64, 8) cells without a clamped point
    assert unclamped.sum() > 30  # a beige/dark-grey cell clamps unless every channel's new mean is mid-range
    diff = (new01 - new01[..., :1, :]) - (old01 - old01[..., :1, :])
    torch.testing.assert_close(diff[unclamped], torch.zeros_like(diff[unclamped]), atol=1e-5, rtol=0)
    # the cells' new means cover the RGB cube, far from beige, where gain and shift about beige cannot go
    means = new01[unclamped].mean(1)  # (K, 3)
    assert means.min() < 0.25 and means.max() > 0.75
    # a beige part: gain and shift keep its red channel >= 0.78 * 0.5 - 0.25; recolor gives it any colour
    beige = torch.tensor(BEIGE).mul(2).sub(1).expand_as(colors).clone()
    shifted = (color_augment(points, beige, schema.WORKSPACE_BOUNDS, COLOR, generator=g) + 1) / 2
    assert shifted[..., 0].min() >= 0.78 * 0.5 - 0.25 - 1e-6
    recoloured = (color_augment(points, beige, schema.WORKSPACE_BOUNDS, RECOLOR, generator=g) + 1) / 2
    assert recoloured[..., 0].min() < 0.05 and recoloured[..., 2].max() > 0.95
    assert abs(float(recoloured.mean()) - 0.5) < 0.05  # uniform over the cube


def test_recolor_mean_ignores_invalid_points_and_points_outside_the_bounds():
    g = torch.Generator().manual_seed(1)
    points, colors = _two_colour_cells(4, g)
    extra_points = points[:, :10] + 0.001  # in the same cells
    outside = points[:, :5].clone()
    outside[..., 0] = schema.WORKSPACE_BOUNDS[3] + 0.5  # beyond x max: clamped into an edge cell
    wild = torch.ones(4, 15, 3)  # white
    all_points = torch.cat([points, extra_points, outside], 1)
    all_colors = torch.cat([colors, wild], 1)
    valid = torch.ones(4, all_points.shape[1], dtype=torch.bool)
    valid[:, 400:410] = False
    a = color_augment(points, colors, schema.WORKSPACE_BOUNDS, RECOLOR, generator=torch.Generator().manual_seed(5))
    b = color_augment(all_points, all_colors, schema.WORKSPACE_BOUNDS, RECOLOR,
                      generator=torch.Generator().manual_seed(5), valid=valid)
    torch.testing.assert_close(b[:, :400], a, atol=1e-6, rtol=0)


def test_color_cell_min_draws_each_samples_cell_edge():
    g = torch.Generator().manual_seed(2)
    # 400 points of one colour along a 0.4 m line in x: a sample's distinct colours = cells the line crosses
    lo = torch.tensor(schema.WORKSPACE_BOUNDS[:3])
    line = lo + torch.tensor([0.3, 0.5, 0.5]) + torch.linspace(0, 0.399, 400)[:, None] * torch.tensor([1.0, 0, 0])
    points, colors = line.expand(128, -1, -1).clone(), torch.zeros(128, 400, 3)
    params = replace(RECOLOR, color_cell_m=0.4, color_cell_min_m=0.05)
    new = color_augment(points, colors, schema.WORKSPACE_BOUNDS, params, generator=g)
    distinct = torch.tensor([len(torch.unique(s, dim=0)) for s in new])  # (128,)
    assert distinct.min() <= 2 and distinct.max() >= 7  # cells from 5 to 40 cm
    fixed = color_augment(points, colors, schema.WORKSPACE_BOUNDS, replace(params, color_cell_min_m=0.0, color_cell_m=0.1),
                          generator=g)
    assert set(torch.tensor([len(torch.unique(s, dim=0)) for s in fixed]).tolist()) <= {4, 5}
    a = color_augment(points, colors, schema.WORKSPACE_BOUNDS, params, generator=torch.Generator().manual_seed(3))
    b = color_augment(points, colors, schema.WORKSPACE_BOUNDS, params, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(a, b)  # seeded -> deterministic


def test_color_mode_and_cell_range_are_checked():
    with pytest.raises(ValueError, match="aug_color_mode"):
        PerAct3DConfig(device="cpu", aug_color_mode="hue")
    with pytest.raises(ValueError, match="aug_color_cell_min_m 0.5"):
        PerAct3DConfig(device="cpu", aug_color_cell_min_m=0.5, aug_color_cell_m=0.4)
    with pytest.raises(ValueError, match="color_mode"):
        color_augment(torch.zeros(1, 2, 3), torch.zeros(1, 2, 3), schema.WORKSPACE_BOUNDS,
                      replace(COLOR, color_mode="hue"))


def test_finger_augment_moves_closed_fingers_only_within_range_and_travel():
    g = torch.Generator().manual_seed(0)
    params = replace(PERACT, finger_m=0.01)
    b = 256
    # proprio (B, 4): gripper open, fingers (scaled), time; even rows closed on a 1.9 cm bar, odd rows open
    closed = torch.arange(b) % 2 == 0
    fingers = torch.where(closed[:, None], torch.tensor([0.0094, -0.0094]), torch.tensor([0.04, -0.04]))
    proprio = torch.cat([(~closed).float()[:, None], fingers * FINGER_SCALE, torch.full((b, 1), 0.2)], 1)
    new = finger_augment(proprio, params, generator=g)
    torch.testing.assert_close(new[~closed], proprio[~closed])  # an open gripper's fingers are not the bar's size
    torch.testing.assert_close(new[:, [0, 3]], proprio[:, [0, 3]])  # gripper state and time untouched
    moved = (new[closed, 1:3] - proprio[closed, 1:3]) / FINGER_SCALE  # (B/2, 2) metres
    torch.testing.assert_close(moved[:, 0], -moved[:, 1])  # the two fingers move apart or together
    assert moved[:, 0].abs().max() <= 0.01 + 1e-6 and moved[:, 0].std() > 0.004  # spread over U(-1 cm, 1 cm)
    assert (moved[:, 0] > 0).any() and (moved[:, 0] < 0).any()
    # clamped to the Panda's travel: left in [0, 0.04] m, right in [-0.04, 0]
    tight = proprio.clone()
    tight[:, 1:3] = torch.tensor([0.002, -0.002]) * FINGER_SCALE
    out = finger_augment(tight, replace(PERACT, finger_m=0.04), generator=g) / FINGER_SCALE
    assert (out[:, 1] >= 0).all() and (out[:, 2] <= 0).all() and (out[:, 1] <= 0.04).all()
    a = finger_augment(proprio, params, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(a, finger_augment(proprio, params, generator=torch.Generator().manual_seed(3)))
