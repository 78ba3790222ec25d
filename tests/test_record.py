"""The recorder on the real world and LeRobot's real dataset reader/writer. The write path shared with the
importer is killed at every stage in test_write_path.py."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from conversion import record
from conversion.reader import open_dataset
from conversion.write_path import staging_dir
from lerobot_peract3d import schema
from lerobot_peract3d.geometry import depth_to_world_points, valid_depth_mask

from tiny_configs import RECORDED_REPO, RECORDED_SEEDS  # noqa: E402

REPO = RECORDED_REPO


def _args(root, *extra):
    return ["--repo-id", REPO, "--root", str(root), *extra]


@pytest.fixture
def recorded(recorded_dataset):
    return recorded_dataset


def _points(depth_hw1, K, T):
    depth = torch.as_tensor(np.asarray(depth_hw1), dtype=torch.float32).reshape(1, 1, 128, 128)
    pts = depth_to_world_points(depth, torch.as_tensor(K).reshape(1, 9).float(), torch.as_tensor(T).reshape(1, 16).float())
    return pts[0].numpy(), valid_depth_mask(depth).reshape(-1).numpy()


def test_read_back_matches_live_simulation(recorded, world):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_peract3d.sim.drawer.world import draw_episode

    ds = LeRobotDataset(REPO, root=recorded, depth_output_unit="m")
    assert ds.meta.total_episodes == len(RECORDED_SEEDS) and ds.num_frames > 200
    meta = json.loads((recorded / schema.METADATA_FILE).read_text())
    assert meta["workspace_bounds"] == list(schema.WORKSPACE_BOUNDS)
    item = ds[0]
    assert item["task"].startswith("open the ")
    seed = int(item["episode.seed"])
    assert seed == RECORDED_SEEDS[0]
    world.reset_episode(draw_episode(seed, "open_drawer", schema.DRAWERS[int(item["episode.drawer"])]))
    live = world.render_frames()
    for cam in schema.CAMERAS:
        stored_depth = item[schema.depth_key(cam)]  # (1, H, W) metres
        assert tuple(stored_depth.shape) == (1, 128, 128)
        p_stored, ok_s = _points(stored_depth, item[schema.intrinsics_key(cam)], item[schema.extrinsics_key(cam)])
        p_live, ok_l = _points(live[cam].depth, live[cam].intrinsics, live[cam].extrinsics)
        ok = ok_s & ok_l
        assert ok.mean() > 0.5, cam
        err = np.linalg.norm(p_stored[ok] - p_live[ok], axis=1)
        assert np.median(err) < 0.005, f"{cam}: median {np.median(err):.4f} m"
        rgb = (item[schema.rgb_key(cam)].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
        assert np.mean(np.abs(rgb.astype(int) - live[cam].rgb.astype(int))) < 2.0, cam


def check_actions_point_at_the_next_keyframe(root, stride: int = 7) -> None:
    """Every `stride`-th row's action is the state of the row its keyframe.next_index names."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(REPO, root=root, depth_output_unit="m")
    cols = ds.hf_dataset.with_format("numpy")
    state = np.stack(cols[schema.STATE_KEY])
    action = np.stack(cols[schema.ACTION_KEY])
    nxt = np.stack(cols[schema.NEXT_KEYFRAME_KEY]).reshape(-1)
    is_kf = np.stack(cols[schema.IS_KEYFRAME_KEY]).reshape(-1)
    episode = np.stack(cols["episode_index"]).reshape(-1)
    frame = np.stack(cols["frame_index"]).reshape(-1)
    for e in np.unique(episode):
        rows = np.flatnonzero(episode == e)  # next_index counts frames within the episode
        kf = frame[rows][is_kf[rows] == 1]
        assert 4 <= len(kf) <= schema.MAX_KEYFRAMES
        for t in rows[::stride]:
            target = rows[0] + nxt[t]
            np.testing.assert_allclose(action[t, :7], state[target, :7], atol=1e-6)
            assert nxt[t] > frame[t] or frame[t] >= kf[-1]
    assert set(np.unique(action[:, 7])) <= {0.0, 1.0}


def test_actions_point_at_the_next_keyframe(recorded):
    check_actions_point_at_the_next_keyframe(recorded)


@pytest.mark.slow
def test_keyframe_frames_keep_peract_replay(tmp_path, capsys):
    """--frames keyframes stores the first frame, every keyframe and every N-th frame, with next_index in rows."""
    root = tmp_path / "kf"
    assert record.main(_args(root, "--episodes", "1", "--seed", str(RECORDED_SEEDS[0]), "--frames", "keyframes",
                             "--every", "15")) == 0
    meta = json.loads((root / schema.METADATA_FILE).read_text())
    assert (meta["frames"], meta["every"]) == ("keyframes", 15)
    check_actions_point_at_the_next_keyframe(root, stride=1)
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    cols = LeRobotDataset(REPO, root=root).hf_dataset.with_format("numpy")
    is_kf = np.stack(cols[schema.IS_KEYFRAME_KEY]).reshape(-1)
    state = np.stack(cols[schema.STATE_KEY])
    assert 4 <= is_kf.sum() <= schema.MAX_KEYFRAMES and 10 < len(is_kf) < 40
    # PerAct's time input falls by one step at each stored keyframe: a keyframe row is never mistaken for the
    # settled rows before it
    time = state[:, -1]
    assert np.all(np.diff(time) <= 0) and len(np.unique(time)) == is_kf.sum() + (is_kf[0] == 0)
    assert record.main(_args(root, "--resume", "--episodes", "1")) == 2  # --frames all into a keyframes dataset
    assert "pass --frames keyframes --every 15" in capsys.readouterr().err


def test_bad_arguments_are_clear(tmp_path, recorded, capsys):
    cases = [
        (_args(tmp_path / "a", "--condition", "purple"), "--condition 'purple' is unknown"),
        (_args(tmp_path / "a", "--drawer", "left"), "--drawer='left' is unknown"),
        (_args(tmp_path / "a", "--episodes", "0"), "--episodes must be at least 1"),
        (_args(tmp_path / "a", "--seed", "100000"), "evaluation's"),
        (_args(recorded), "already exists; pass --resume"),
        (_args(tmp_path / "a", "--resume"), "no LeRobot dataset"),
    ]
    (tmp_path / "file").write_text("x")
    cases.append((_args(tmp_path / "file"), "is a file"))
    foreign = tmp_path / "foreign" / "meta"
    foreign.mkdir(parents=True)
    (foreign / "info.json").write_text(json.dumps({"features": {}}))
    cases.append((_args(tmp_path / "foreign", "--resume"), "not a peract3d dataset"))
    for bad_id in ("../x", "/abs/path", "a b"):  # ids that would escape $HF_LEROBOT_HOME, or no Hub id at all
        cases.append((["--repo-id", bad_id, "--root", str(tmp_path / "b")], "not a Hub-style repo id"))
    cases.append((_args("/proc/peract3d_no_such_dataset"), "cannot write in /proc"))  # read-only, even for root
    for argv, message in cases:
        assert record.main(argv) == 2
        assert message in capsys.readouterr().err, argv
    assert (tmp_path / "file").read_text() == "x"
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_a_second_recorder_on_the_same_root_stops_at_once(tmp_path, capsys):
    import fcntl

    root = tmp_path / "ds"
    with open(tmp_path / ".ds.lock", "a+") as held:  # what a running recorder holds
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        t = time.perf_counter()
        assert record.main(_args(root, "--episodes", "1")) == 2
        assert time.perf_counter() - t < 5  # before any simulation
    assert "another recorder is writing" in capsys.readouterr().err
    assert not root.exists()


def _record_and_kill_mid_episode(root: Path, stderr: Path, sig: int, *extra: str) -> None:
    """Run the recorder CLI, wait for its first finished (staged) episode, then send `sig` during the next."""
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    cmd = [sys.executable, "-m", "conversion.record", *_args(root, *extra)]
    # a shell that starts this test in the background hands its children SIGINT ignored: give it back
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=open(stderr, "w"),
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    first_done = staging_dir(root) / "episode-000000"
    deadline = time.time() + 240
    while time.time() < deadline and not first_done.is_dir():
        time.sleep(0.5)
    time.sleep(3.0)
    proc.send_signal(sig)
    proc.wait(timeout=120)


@pytest.mark.slow
def test_killed_mid_episode_keeps_finished_episodes_and_resumes(tmp_path):
    """SIGINT during an episode commits the finished ones before exiting, and counts them; SIGKILL leaves the
    finished ones staged, and our reader (or the next recorder run) commits them; --resume continues with the
    next seed. (Kills at each stage of the write itself: test_write_path.py.)"""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path / "ds"
    _record_and_kill_mid_episode(root, tmp_path / "sigint.txt", signal.SIGINT, "--episodes", "3", "--seed", "10")
    assert "interrupted: 1 finished episodes are saved" in (tmp_path / "sigint.txt").read_text()
    assert not staging_dir(root).exists()
    ds = LeRobotDataset(REPO, root=root, depth_output_unit="m")
    assert ds.meta.total_episodes == 1
    _ = ds[ds.num_frames - 1]
    _record_and_kill_mid_episode(root, tmp_path / "sigkill.txt", signal.SIGKILL, "--episodes", "2", "--resume")
    assert staging_dir(root).is_dir()  # the finished episode waits there
    ds = open_dataset(REPO, root)
    assert ds.meta.total_episodes == 2 and not staging_dir(root).exists()
    _ = ds[ds.num_frames - 1]
    seeds = np.unique(np.stack(ds.hf_dataset.with_format("numpy")["episode.seed"]))
    assert seeds.tolist() == [10, 11]  # the resumed run went on from the next seed


def test_sigint_reported_from_compiled_code_is_the_same_clean_stop(tmp_path, monkeypatch, capsys):
    """SIGINT that lands inside robosuite's numba kernels reaches Python as a SystemError caused by the
    KeyboardInterrupt: the recorder stops as cleanly as for a plain SIGINT (finished episodes committed, exit 130).
    The kernel's report is raised here at the second episode; the first episode is recorded for real."""
    import lerobot_peract3d.sim.demo as demo_module

    real, calls = demo_module.record_demo, []

    def record_then_interrupted(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            try:
                raise KeyboardInterrupt
            except KeyboardInterrupt as e:
                raise SystemError("opspace_matrices returned a result with an exception set") from e
        return real(*args, **kwargs)

    monkeypatch.setattr(demo_module, "record_demo", record_then_interrupted)
    root = tmp_path / "ds"
    assert record.main(_args(root, "--episodes", "3", "--seed", "10", "--frames", "keyframes")) == 130
    assert "interrupted: 1 finished episodes are saved" in capsys.readouterr().err
    assert open_dataset(REPO, root).meta.total_episodes == 1 and not staging_dir(root).exists()


def test_a_system_error_of_another_cause_is_not_taken_for_an_interrupt():
    assert not record.interrupted(SystemError("a bug"))
    try:
        try:
            raise ValueError("inner")
        except ValueError as e:
            raise SystemError("wrapped") from e
    except SystemError as e:
        assert not record.interrupted(e)


def test_offline_by_repo_id_from_hf_lerobot_home(recorded, tmp_path):
    """A dataset under $HF_LEROBOT_HOME/<repo_id> opens by repo id alone with the Hub switched off."""
    import shutil

    home = tmp_path / "lerobot_home"
    shutil.copytree(recorded, home / REPO)
    code = ("from conversion.reader import open_dataset; from lerobot_peract3d import schema; "
            f"ds = open_dataset('{REPO}'); d = ds[0][schema.depth_key('front')]; "
            "print(ds.meta.total_episodes, float(d[d > 0].median()))")
    env = {**os.environ, "HF_LEROBOT_HOME": str(home), "HF_HUB_OFFLINE": "1"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    episodes, median_depth = out.stdout.split()[-2:]
    assert int(episodes) == len(RECORDED_SEEDS) and 0.5 < float(median_depth) < 3.0  # metres, not mm


def test_open_dataset_refuses_a_foreign_dataset(tmp_path):
    from conversion.dataset_format import SchemaError, check_schema

    (tmp_path / "meta").mkdir()
    (tmp_path / "meta" / "info.json").write_text(json.dumps({"features": {}}))
    with pytest.raises(SchemaError, match="not a peract3d dataset"):
        check_schema(tmp_path)


def test_push_is_lerobots_push_to_hub(recorded, monkeypatch):
    """--push-to-hub is one call of LeRobot's own push_to_hub on the recorded dataset (no network here)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot.datasets.utils import create_lerobot_dataset_card

    calls = []
    monkeypatch.setattr(LeRobotDataset, "push_to_hub", lambda self, **kw: calls.append((self.repo_id, self.root, kw)))
    record.push("user/open_drawer", recorded, private=True)
    (repo_id, root, kw), = calls
    assert (repo_id, root, kw.pop("private")) == ("user/open_drawer", recorded, True)
    # the card LeRobot's push renders from those arguments (its own template, offline)
    card = str(create_lerobot_dataset_card(dataset_info=LeRobotDataset(REPO, root=recorded).meta.info, **kw))
    for text in ("peract3d", "rgbd", "robosuite", "camera-to-world, OpenCV axes", "observation.images.front_depth",
                 "Self-Supervised 3D Representation Learning for Robotics", "Perceiver-Actor", '"total_episodes": 2'):
        assert text in card, text


def test_inspect_draws_the_fused_cloud(recorded, tmp_path):
    from PIL import Image

    from conversion import inspect

    out = tmp_path / "view.png"
    assert inspect.main([str(recorded), "--episode", "1", "--frame", "30", "--out", str(out)]) == 0
    img = np.asarray(Image.open(out).convert("RGB"))
    assert img.shape[0] > 400 and img.std() > 10  # a real picture, not a blank canvas
    assert inspect.main([str(recorded), "--episode", "0", "--frame", "99999", "--out", str(out)]) == 2


def test_inspect_logs_the_fused_cloud_and_camera_poses_for_rerun(recorded, tmp_path):
    """The .rrd read back: per logged frame, the fused cloud (as many points as the policy's reader keeps) and
    every camera's pose and pinhole equal to the frame's calibration."""
    import rerun as rr

    from conversion import inspect
    from conversion.dataset_format import dataset_metadata
    from conversion.reader import open_dataset

    out = tmp_path / "episode.rrd"
    assert inspect.main([str(recorded), "--episode", "0", "--rerun", str(out), "--stride", "40"]) == 0
    ds = open_dataset(RECORDED_REPO, root=recorded, episodes=[0])
    bounds = dataset_metadata(recorded)["workspace_bounds"]
    logged = {}  # entity path -> record batches, in logging order
    for chunk in rr.experimental.RrdReader(out).store().stream().to_chunks():
        logged.setdefault(str(chunk.entity_path), []).append(chunk.to_record_batch())

    def rows(path: str, column: str) -> list:
        return [r for b in logged[path] for r in b.column(column).to_pylist()]

    frames = list(range(0, ds.num_frames, 40))
    assert len(frames) >= 2
    clouds = rows("/world/cloud", "Points3D:positions")
    assert len(clouds) == len(frames)
    lo, hi = np.array(bounds[:3]), np.array(bounds[3:])
    for i, cloud in zip(frames, clouds):
        pts = np.asarray(cloud)
        assert len(pts) == len(inspect.fused_cloud(ds[i], bounds)[0]) > 1000
        assert ((pts >= lo - 1e-6) & (pts <= hi + 1e-6)).all()
    item = ds[frames[-1]]
    for cam in schema.CAMERAS:
        T = item[schema.extrinsics_key(cam)].reshape(4, 4).numpy()
        K = item[schema.intrinsics_key(cam)].reshape(3, 3).numpy()
        translation = np.asarray(rows(f"/world/{cam}", "Transform3D:translation")[-1]).reshape(3)
        np.testing.assert_allclose(translation, T[:3, 3], atol=1e-5)
        pinhole = np.asarray(rows(f"/world/{cam}/image", "Pinhole:image_from_camera")[-1]).reshape(3, 3).T
        np.testing.assert_allclose(pinhole, K, atol=1e-4)  # rerun stores the matrix column-major


@pytest.mark.parametrize("damage", ["truncated data file", "episode count ahead of the metadata", "deleted data file"])
def test_resume_refuses_an_inconsistent_dataset_and_overwrites_nothing(recorded, tmp_path, capsys, damage):
    """The states an interrupted write (or a user) leaves: --resume refuses, names the problem, writes nothing;
    open_dataset says the same instead of LeRobot's DatasetGenerationError or a Hub fallback."""
    import shutil

    from conversion.dataset_format import DatasetError
    from conversion.reader import open_dataset

    root = tmp_path / "ds"
    shutil.copytree(recorded, root)
    last = sorted((root / "data").glob("chunk-*/file-*.parquet"))[-1]
    info_path = root / "meta" / "info.json"
    if damage == "truncated data file":
        last.write_bytes(last.read_bytes()[: last.stat().st_size // 2])
        expected = f"{last.relative_to(root)} is unreadable"
    elif damage == "episode count ahead of the metadata":
        info = json.loads(info_path.read_text())
        info["total_episodes"] += 1
        info_path.write_text(json.dumps(info))
        expected = "counts 3 episodes but meta/episodes holds 2"
    else:
        last.unlink()
        expected = f"data file {last.relative_to(root)} is missing"
    before = {p: p.read_bytes() for p in root.rglob("*") if p.is_file()}
    assert record.main(_args(root, "--episodes", "1", "--resume")) == 2
    err = capsys.readouterr().err
    assert "is inconsistent, so nothing was written" in err and expected in err, err
    assert {p: p.read_bytes() for p in root.rglob("*") if p.is_file()} == before
    with pytest.raises(DatasetError, match=expected.replace(".", r"\.")):
        open_dataset(REPO, root)


@pytest.mark.slow
def test_lerobot_edit_dataset_output_still_opens_and_trains(recorded, tmp_path):
    """LeRobot's own tools write fresh metadata (no meta/peract3d.json): delete an episode, then merge with the
    original; our reader still knows the schema from the features' info, and the policy trains on the result."""
    from lerobot_peract3d.configuration_peract3d import PerAct3DConfig
    from lerobot_peract3d.modeling_peract3d import PerAct3DPolicy
    from tiny_configs import TINY_POLICY

    edit = str(Path(sys.executable).with_name("lerobot-edit-dataset"))
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    cut, merged = tmp_path / "cut", tmp_path / "merged"
    for cmd in ([edit, f"--repo_id={REPO}", f"--root={recorded}", "--new_repo_id=local/cut", f"--new_root={cut}",
                 "--operation.type=delete_episodes", "--operation.episode_indices=[0]"],
                [edit, "--new_repo_id=local/merged", f"--new_root={merged}", "--operation.type=merge",
                 f"--operation.repo_ids=['local/cut', '{REPO}']", f"--operation.roots=['{cut}', '{recorded}']"]):
        r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    assert not (merged / schema.METADATA_FILE).exists()  # LeRobot's tools drop our file: the info carries it
    info = json.loads((merged / "meta" / "info.json").read_text())["features"]
    assert "camera-to-world" in info[schema.extrinsics_key("front")]["info"]["convention"]
    assert open_dataset("local/cut", cut).meta.total_episodes == 1
    ds = open_dataset("local/merged", merged)
    assert ds.meta.total_episodes == 3
    policy = PerAct3DPolicy(PerAct3DConfig(**TINY_POLICY))
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    loader = torch.utils.data.DataLoader(ds, batch_size=2, shuffle=True, generator=torch.Generator().manual_seed(0))
    for _, batch in zip(range(2), loader):
        loss, _ = policy.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        assert torch.isfinite(loss)


@pytest.mark.slow
def test_en_route_frames_leave_out_only_the_arrived_replay_frames(world):
    """--frames keyframes-en-route keeps PerAct's replay less the frames that already hold their next keyframe's
    pose and gripper: on the top-drawer training seed the arm settles slowly, so many replay frames are stays."""
    from scipy.spatial.transform import Rotation

    from lerobot_peract3d.keyframes import MERGE_POS_M, MERGE_ROT_RAD
    from lerobot_peract3d.sim.demo import record_demo
    from lerobot_peract3d.sim.drawer.expert import plan
    from lerobot_peract3d.sim.drawer.world import draw_episode

    demo = record_demo(world, draw_episode(RECORDED_SEEDS[1], "open_drawer", "random"), plan)
    assert demo.success and demo.episode.drawer == "top"
    replay = record.kept_frames(demo, "keyframes", 10).frames
    en_route = record.kept_frames(demo, "keyframes-en-route", 10).frames
    arrived = demo.arrived_frames()
    assert en_route == [t for t in replay if not arrived[t]] and len(en_route) < len(replay)
    assert {0, *demo.keyframes} <= set(en_route)
    actions = demo.frame_actions()
    for t in set(en_route) - {0, *demo.keyframes}:  # each kept replay frame still has somewhere to go
        far = np.linalg.norm(demo.states[t, :3] - actions[t, :3]) >= MERGE_POS_M
        turn = (Rotation.from_quat(demo.states[t, 3:7]).inv() * Rotation.from_quat(actions[t, 3:7])).magnitude()
        assert far or turn >= MERGE_ROT_RAD or demo.gripper_open[t] != actions[t, 7]
