"""The cabinet world, its cameras, the expert and the keyframe action space, on the real robosuite."""

from dataclasses import replace

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from lerobot_peract3d import schema
from lerobot_peract3d.action_codec import ActionCodec
from lerobot_peract3d.configuration_peract3d import PerAct3DConfig
from lerobot_peract3d.dataset_contract import resolve_config
from lerobot_peract3d.geometry import depth_to_world_points, valid_depth_mask
from lerobot_peract3d.sim.drawer.cabinet import spec_for
from lerobot_peract3d.sim.cameras import InvalidFrameError, validate_frame
from lerobot_peract3d.sim.demo import record_demo
from lerobot_peract3d.sim.drawer.expert import plan
from lerobot_peract3d.sim.drawer.env import DrawerKeyframeEnv
from lerobot_peract3d.sim.keyframe_env import check_action, execute_keyframe
from lerobot_peract3d.sim.drawer.world import SUCCESS_OPENING_M, draw_episode


def test_unknown_names_are_clear_errors():
    with pytest.raises(ValueError, match="unknown condition 'blue_drawer'"):
        draw_episode(0, "blue_drawer")
    with pytest.raises(ValueError, match="drawer='left' is unknown"):
        draw_episode(0, "open_drawer", "left")
    with pytest.raises(ValueError, match="unknown condition"):
        DrawerKeyframeEnv(condition="nope")


def test_cycled_drawers_take_turns_on_the_same_poses():
    """--drawer cycle balances the demos' drawers by seed and leaves each seed's pose and appearance as drawn."""
    cycled = [draw_episode(seed, "open_drawer", "cycle") for seed in range(6)]
    assert [e.drawer for e in cycled] == ["top", "middle", "bottom"] * 2
    for e in cycled:
        drawn = draw_episode(e.seed, "open_drawer", "random")
        assert (e.cabinet_xy, e.cabinet_yaw, e.cabinet) == (drawn.cabinet_xy, drawn.cabinet_yaw, drawn.cabinet)
    assert len({e.cabinet_xy for e in cycled}) == 6


def test_variations_differ_from_training_and_are_seeded():
    base = spec_for("open_drawer", np.random.default_rng(0))
    for cond in schema.CONDITIONS[1:]:
        specs = [draw_episode(s, cond).cabinet for s in range(6)]
        assert all(s != base for s in specs), cond
        assert draw_episode(3, cond) == draw_episode(3, cond)
    colours = {draw_episode(s, "random_color_frames").cabinet.frame_rgba for s in range(10)}
    assert len(colours) > 3 and base.frame_rgba not in colours
    assert draw_episode(0, "small_body").cabinet.width < base.width


def _world_points(frame):
    depth = torch.from_numpy(frame.depth).permute(2, 0, 1)[None]
    pts = depth_to_world_points(depth, torch.from_numpy(frame.intrinsics)[None], torch.from_numpy(frame.extrinsics)[None])
    keep = valid_depth_mask(depth).reshape(1, -1)
    return pts[keep].numpy()


def test_table_and_two_cameras_agree_on_the_cabinet(world):
    world.reset_episode(draw_episode(5))
    frames = world.render_frames()
    for f in frames.values():
        assert f.rgb.dtype == np.uint8 and f.depth.dtype == np.float32 and f.depth.shape == (128, 128, 1)
    # points on the cabinet: inside its footprint in its own frame, above the table
    body = world.sim.data.body_xpos[world.cabinet_body_id]
    rot = world.sim.data.body_xmat[world.cabinet_body_id].reshape(3, 3)
    spec = world.episode.cabinet

    def on_front(p):  # the drawer fronts, which both shoulder cameras see (handles excluded)
        local = (p - body) @ rot
        return (np.abs(local[:, 0] - spec.depth / 2) < 0.03) & (np.abs(local[:, 1]) < spec.width / 2 - 0.03) & (
            local[:, 2] > 0.05) & (local[:, 2] < spec.height)

    left, right = _world_points(frames["left_shoulder"]), _world_points(frames["right_shoulder"])
    left, right = left[on_front(left)], right[on_front(right)]
    assert len(left) > 100 and len(right) > 100
    sparse, dense = sorted((left, right), key=len)  # each sparse point is a surface the dense cloud also saw
    d, _ = cKDTree(dense).query(sparse)
    assert np.median(d) < 0.01, f"median disagreement {np.median(d):.4f} m"
    # and the table top is where the model puts it
    pts = _world_points(frames["left_shoulder"])  # a strip of bare table beside the robot
    table = pts[(np.abs(pts[:, 2] - 0.8) < 0.02) & (pts[:, 0] < 0.0) & (pts[:, 1] > 0.3)]
    assert len(table) > 100 and abs(np.median(table[:, 2]) - 0.8) < 0.005


def test_two_worlds_in_one_process_each_render_their_own_scene(world):
    """lerobot-eval holds an env per task in one process, and a closed env's GL context goes with it: each world
    must render its own scene whatever context another world made current since."""
    from lerobot_peract3d.sim.drawer.world import CabinetWorld

    world.reset_episode(draw_episode(5))
    before = world.render_frames()
    other = CabinetWorld(draw_episode(6))  # its context is now the current one
    other.reset_episode(draw_episode(6))
    theirs = other.render_frames()
    again = world.render_frames()
    other.close()  # and now freed
    after_close = world.render_frames()
    for cam in before:
        assert not np.array_equal(theirs[cam].depth, before[cam].depth), cam
        for frames in (again, after_close):
            np.testing.assert_array_equal(frames[cam].rgb, before[cam].rgb, err_msg=cam)
            np.testing.assert_array_equal(frames[cam].depth, before[cam].depth, err_msg=cam)


def test_corrupted_frame_is_caught(world, monkeypatch):
    rgb = np.zeros((8, 8, 3), np.uint8)
    depth = np.full((8, 8), 0.99, np.float32)
    validate_frame("front", rgb, depth)
    depth[2, 3] = -1e38  # what robosuite's unwritten np.empty buffer looks like
    with pytest.raises(InvalidFrameError, match="camera 'front'.*1 depth pixels"):
        validate_frame("front", rgb, depth)
    depth[2, 3] = np.nan
    with pytest.raises(InvalidFrameError):
        validate_frame("front", rgb, depth)
    # a corrupted render from the real simulator is refused before anyone sees it
    real_render = world.sim.render

    def corrupted(*args, **kwargs):
        rgb, dep = real_render(*args, **kwargs)
        dep = dep.copy()
        dep[0, :5] = -1e38
        return rgb, dep

    monkeypatch.setattr(world.sim, "render", corrupted)
    with pytest.raises(InvalidFrameError):
        world.render_frames()


@pytest.mark.parametrize("condition,drawer,seed", [("open_drawer", "bottom", 1), ("small_body", "top", 2),
                                                    ("square_handles", "middle", 3)])
@pytest.mark.slow
def test_expert_opens_and_keyframe_replay_opens(world, condition, drawer, seed):
    demo = record_demo(world, draw_episode(seed, condition, drawer), plan)
    assert demo.success and world.drawer_opening(drawer) > SUCCESS_OPENING_M
    others = [d for d in schema.DRAWERS if d != drawer]
    assert all(world.drawer_opening(d) < 0.02 for d in others)
    joints = world.fixture_joints()  # the drawers' slides, none of the robot's joints
    assert len(joints) == len(schema.DRAWERS)
    assert [v for k, v in joints.items() if k.endswith(f"{drawer}_slide")] == [world.drawer_opening(drawer)]
    assert 4 <= len(demo.keyframes) <= schema.MAX_KEYFRAMES
    assert demo.keyframe_names() == list(schema.EXPERT_KEYFRAME_NAMES)  # the names the benchmarks report by
    actions = demo.frame_actions()
    assert actions.shape == (demo.num_frames, schema.ACTION_DIM)
    # the keyframe action at a keyframe's predecessor is that keyframe's pose
    k0 = demo.keyframes[0]
    np.testing.assert_allclose(actions[k0 - 1, :3], demo.states[k0, :3])
    # replayed as the policy would act: through the codec (1 cm voxel centres, 5 deg bins of the grasp's
    # canonical mirror), the env reaching the nearer mirror
    cfg = PerAct3DConfig(device="cpu")
    resolve_config(cfg)
    codec = ActionCodec(cfg.scene_bounds, cfg.voxel_size, cfg.rotation_resolution_deg)
    t = codec.encode(torch.from_numpy(demo.keyframe_actions()).float())
    world.reset_episode(demo.episode)
    gripper_open = True
    for a in codec.action_from_classes(t.voxel, t.rotation, t.gripper, t.collision).numpy():
        gripper_open = execute_keyframe(world, a, gripper_open)
    assert world.drawer_opening(drawer) > SUCCESS_OPENING_M


@pytest.mark.slow
def test_a_pressing_waypoints_keyframes_are_its_pose_as_sent(world):
    """A press (`Waypoint.press`) changes no motion, only its keyframes' pose: the pull's keyframes (its stop and
    its gripper change) become the pull target; the others (the grasp's gripper change among them, whose rest runs
    into the pull's first frames) stay the poses reached."""
    episode = draw_episode(1, "open_drawer", "bottom")

    def pull_presses(w):
        return [replace(wp, press=wp.name == "pull") for wp in plan(w)]

    plain = record_demo(world, episode, plan)
    world.reset_episode(episode)
    pull = pull_presses(world)[2]
    pressed = record_demo(world, episode, pull_presses)
    np.testing.assert_array_equal(pressed.states, plain.states)
    assert pressed.keyframes == plain.keyframes
    before, after = plain.keyframe_actions(), pressed.keyframe_actions()
    closed = [k for k, t in enumerate(plain.keyframes) if plain.gripper_open[t] == 0]
    pulls = [closed[0] + 1, closed[0] + 2]  # after the grasp's gripper change: the pull's stop, then its opening
    assert plain.gripper_open[plain.keyframes[pulls[1]]] == 1
    others = [k for k in range(len(before)) if k not in pulls]
    np.testing.assert_array_equal(after[others], before[others])
    np.testing.assert_allclose(after[pulls, :3], np.stack([pull.pos] * 2), atol=1e-6)
    assert np.linalg.norm(before[pulls[0], :3] - pull.pos) > 1e-3  # the reached pose was elsewhere
    np.testing.assert_array_equal(after[:, 7:], before[:, 7:])


def test_bad_keyframe_actions():
    good = np.array([0.0, 0.0, 1.0, 0, 0, 0, 1, 1, 0], float)
    with pytest.raises(ValueError, match="non-finite values in \\['y'\\]"):
        check_action(np.where(np.arange(9) == 1, np.nan, good), schema.WORKSPACE_BOUNDS)
    for qw in (0.01, 2.0):  # a zero or a doubled quaternion is a bug upstream, refused as the codec does
        with pytest.raises(ValueError, match="norm"):
            check_action(np.r_[good[:3], [0, 0, 0, qw], good[7:]], schema.WORKSPACE_BOUNDS)
    with pytest.raises(ValueError, match="9 values"):
        check_action(good[:7], schema.WORKSPACE_BOUNDS)
    pos, rot, _ = check_action(np.r_[[5.0, -5.0, 0.0], [0, 0, 0, 1.05], good[7:]], schema.WORKSPACE_BOUNDS)  # rounding: normalized
    lo, hi = np.array(schema.WORKSPACE_BOUNDS[:3]), np.array(schema.WORKSPACE_BOUNDS[3:])
    assert np.all(pos >= lo) and np.all(pos <= hi) and np.isclose(np.linalg.norm(rot.as_quat()), 1)


def test_keyframe_env_gym_api():
    import gymnasium as gym

    import lerobot_policy_peract3d  # noqa: F401  registers the gym ids

    env = gym.make("gym_robosuite_drawer/open_drawer", disable_env_checker=True)
    obs, info = env.reset(seed=0)
    assert info["task"].startswith("open the ") and info["episode_seed"] >= 100_000
    assert set(obs["pixels"]) == set(schema.CAMERAS)
    assert obs[schema.env_obs_key(schema.depth_key("wrist"))].shape == (128, 128, 1)
    assert obs["agent_pos"].shape == (schema.STATE_DIM,)
    assert env.observation_space.contains(obs)
    pos = obs["agent_pos"][:3] + np.array([0.0, 0.0, 0.05])
    obs, reward, terminated, truncated, info = env.step(np.r_[pos, obs["agent_pos"][3:7], 1.0, 0.0])
    assert not info["is_success"] and reward == 0.0 and not terminated
    assert np.linalg.norm(obs["agent_pos"][:3] - pos) < 0.01
    assert env.render().shape == (256, 256, 3)
    env.close()
