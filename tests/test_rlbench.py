"""The RLBench importer: conventions (depth packing, PyRep's calibration, keyframes), safe pickle loading, bad
input, the imported dataset through the policy, and (where ../shared is present) PerAct's own demos.

The unit tests write small RLBench-format episodes themselves (tests/rlbench_episode.py); the tests marked
`shared_rlbench` read the three real demos in ../shared/data/rlbench and skip cleanly without them."""

from __future__ import annotations

import json
import os
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from conversion import rlbench
from conversion.rlbench_format import (
    PERACT_CAMERAS, PERACT_SCENE_BOUNDS, RLBenchFormatError, decode_depth, find_episodes, load_episode,
    opencv_calibration,
)
from lerobot_peract3d.safe_pickle import RefusedGlobalError, load_restricted
from lerobot_peract3d import schema
from lerobot_peract3d.geometry import depth_to_world_points
from rlbench_episode import CAMERAS, FAR, NEAR, NUM_FRAMES, pack_depth, write_episode

SHARED = Path(os.environ.get("PERACT3D_RLBENCH_DEMOS", Path(__file__).resolve().parents[2] / "shared" / "data" / "rlbench"
                             / "open_drawer" / "all_variations" / "episodes"))
shared_rlbench = pytest.mark.skipif(not SHARED.is_dir(), reason=f"needs PerAct's RLBench demos in {SHARED} "
                                    "(../shared/data/rlbench, not part of the project)")
# ../shared/data/rlbench/README.md: episode -> (variation, instruction, frames, PerAct's keyframes)
SHARED_EPISODES = {0: (2, "open the top drawer", 125, [70, 85, 124]),
                   1: (1, "open the middle drawer", 108, [64, 77, 107]),
                   2: (0, "open the bottom drawer", 105, [62, 75, 104])}


@pytest.fixture
def episodes(tmp_path) -> Path:
    """Two synthetic episodes in PerAct's layout, cameras front (32x32) and wrist (24x40)."""
    src = tmp_path / "src" / "all_variations" / "episodes"
    write_episode(src / "episode0", variation=0)
    write_episode(src / "episode1", variation=1, box=(0.25, -0.05, 0.9))
    return src


def run_import(src: Path, root: Path, *extra: str) -> int:
    return rlbench.main(["--src", str(src), "--repo-id", "local/rlbench_test", "--root", str(root),
                         "--cameras", *CAMERAS, *extra])


def raw_world_points(depth: np.ndarray, k: np.ndarray, t: np.ndarray) -> np.ndarray:
    """../shared/data/rlbench/README.md's formula with PyRep's raw K and T: T @ [(u-cx) z/fx, (v-cy) z/fy, z, 1]."""
    h, w = depth.shape
    v, u = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    cam = np.stack([(u - k[0, 2]) * depth / k[0, 0], (v - k[1, 2]) * depth / k[1, 1], depth, np.ones_like(depth)], -1)
    return (cam.reshape(-1, 4) @ t.T)[:, :3]


def project_points(depth: np.ndarray, k_raw: np.ndarray, t_raw: np.ndarray) -> np.ndarray:
    """The project's back-projection of the converted calibration."""
    k, t = opencv_calibration(k_raw, t_raw)
    return depth_to_world_points(torch.from_numpy(depth).double()[None, None], torch.from_numpy(k)[None],
                                 torch.from_numpy(t)[None])[0].numpy()


def test_depth_packing_decodes_to_metres_within_the_24_bit_step():
    metres = np.linspace(NEAR, FAR, 64 * 64).reshape(64, 64)
    decoded = decode_depth(pack_depth(metres), NEAR, FAR)
    assert decoded.dtype == np.float32
    np.testing.assert_allclose(decoded, metres, atol=(FAR - NEAR) / 2**24 + 1e-6)
    assert decode_depth(np.array([[[255, 255, 255]]], np.uint8), 0.01, 3.2)[0, 0] == pytest.approx(3.2)
    assert decode_depth(np.zeros((1, 1, 3), np.uint8), 0.01, 3.2)[0, 0] == pytest.approx(0.01)


def test_converted_calibration_gives_rlbench_world_points():
    """PyRep's negative focal lengths and axes, converted to OpenCV's, back-project every pixel to the world point
    RLBench's own formula gives, for random cameras."""
    rng = np.random.default_rng(0)
    from scipy.spatial.transform import Rotation

    for _ in range(5):
        k = np.array([[-rng.uniform(80, 300), 0, rng.uniform(50, 70)], [0, -rng.uniform(80, 300), rng.uniform(50, 70)],
                      [0, 0, 1]])
        t = np.eye(4)
        t[:3, :3], t[:3, 3] = Rotation.random(random_state=rng).as_matrix(), rng.uniform(-1, 1, 3)
        depth = rng.uniform(0.3, 3.0, (24, 32))
        np.testing.assert_allclose(project_points(depth, k, t), raw_world_points(depth, k, t), atol=1e-6)
        kc, tc = opencv_calibration(k, t)
        assert kc[0, 0] > 0 and kc[1, 1] > 0 and np.isclose(np.linalg.det(tc[:3, :3]), 1.0)


def test_malicious_pickle_is_refused_before_it_runs(tmp_path):
    marker = tmp_path / "pwned"

    class RunsCode:
        def __reduce__(self):
            return os.system, (f"touch {marker}",)

    evil = tmp_path / "low_dim_obs.pkl"
    evil.write_bytes(pickle.dumps(RunsCode()))
    with pytest.raises(RefusedGlobalError, match=r"low_dim_obs.pkl: refused to load the global (posix|os)\.system"):
        load_restricted(evil, {("numpy", "ndarray"): np.ndarray})
    assert not marker.exists()
    assert load_restricted(_dump(tmp_path, [1, "a", {"b": 2.0}]), {}) == [1, "a", {"b": 2.0}]  # plain data needs no global


def _dump(folder: Path, obj) -> Path:
    path = folder / "plain.pkl"
    path.write_bytes(pickle.dumps(obj))
    return path


def test_import_writes_the_schema_with_calibration_keyframes_and_labels(episodes, tmp_path):
    from conversion.dataset_format import check_schema, dataset_metadata
    from conversion.reader import open_dataset

    root = tmp_path / "ds"
    assert run_import(episodes, root) == 0
    check_schema(root)
    meta = dataset_metadata(root)
    assert meta["source"] == schema.SOURCE_RLBENCH and meta["cameras"] == list(CAMERAS)
    assert meta["workspace_bounds"] == list(PERACT_SCENE_BOUNDS)
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["features"][schema.ACTION_KEY]["info"][schema.SCENE_BOUNDS_INFO] == list(PERACT_SCENE_BOUNDS)
    assert info["features"][schema.depth_key("wrist")]["shape"] == [24, 40, 1]
    assert info["features"][schema.depth_key("wrist")]["info"]["depth_unit"] == "m"
    ds = open_dataset("local/rlbench_test", root)
    assert ds.num_episodes == 2 and ds.num_frames == 2 * NUM_FRAMES
    src = load_episode(find_episodes(episodes)[1], list(CAMERAS))
    item = ds[NUM_FRAMES + 4]  # episode 1, frame 4
    assert item["task"] == "open the drawer number 1"
    assert int(item[schema.EPISODE_VARIATION_KEY]) == 1 and int(item[schema.EPISODE_SOURCE_INDEX_KEY]) == 1
    np.testing.assert_allclose(item[schema.depth_key("wrist")][0].numpy(), src.depth("wrist", 4)[..., 0], atol=1e-6)
    assert item[schema.rgb_key("front")].shape == (3, 32, 32)
    # calibration: the stored OpenCV matrices reproduce RLBench's formula on the stored depth
    k, t = src.misc[4]["wrist_camera_intrinsics"], src.misc[4]["wrist_camera_extrinsics"]
    stored = depth_to_world_points(item[schema.depth_key("wrist")][None].double(),
                                   item[schema.intrinsics_key("wrist")].double(), item[schema.extrinsics_key("wrist")].double())
    np.testing.assert_allclose(stored[0].numpy(), raw_world_points(src.depth("wrist", 4)[..., 0].astype(np.float64), k, t),
                               atol=1e-4)
    # keyframes by PerAct's rule: the rest at 3-5 stops at 3, the gripper closes at 6, the last frame 9
    rows = [ds[NUM_FRAMES + i] for i in range(NUM_FRAMES)]
    assert [i for i, r in enumerate(rows) if int(r[schema.IS_KEYFRAME_KEY])] == [3, 6, 9]
    assert [int(r[schema.NEXT_KEYFRAME_KEY]) for r in rows] == [3, 3, 3, 6, 6, 6, 9, 9, 9, 9]
    act = rows[4][schema.ACTION_KEY].numpy()  # the next keyframe (6): its pose, gripper closed, and frame 5's flag
    np.testing.assert_allclose(act[:3], src.gripper_pose[6, :3], atol=1e-6)
    assert act[7] == 0.0 and act[8] == 0.0  # ignore_collisions of frame 5, the one before the keyframe
    assert rows[8][schema.ACTION_KEY][8] == 1.0  # frame 8 -> keyframe 9, whose predecessor has the flag set
    state = rows[7][schema.STATE_KEY].numpy()
    np.testing.assert_allclose(state[schema.STATE_SLICES["fingers"]], [0.0, -0.0])  # closed
    assert state[schema.STATE_SLICES["time"]][0] == pytest.approx(1 - 2 * 2 / schema.MAX_KEYFRAMES)  # 2 reached


def test_keyframes_mode_keeps_peracts_replay_and_resume_adds_only_new_episodes(episodes, tmp_path):
    from conversion.reader import open_dataset

    root = tmp_path / "ds"
    assert run_import(episodes, root, "--frames", "keyframes", "--every", "4", "--episodes", "0") == 0
    ds = open_dataset("local/rlbench_test", root)
    assert ds.num_frames == len({0, 4, 8, 3, 6, 9})
    assert run_import(episodes, root, "--frames", "all", "--resume") == 2  # another frame selection is refused
    assert run_import(episodes, root, "--frames", "keyframes", "--every", "4", "--resume") == 0
    ds = open_dataset("local/rlbench_test", root)
    assert ds.num_episodes == 2 and ds.num_frames == 12
    assert run_import(episodes, root, "--frames", "keyframes", "--every", "4", "--resume") == 0  # nothing new
    assert open_dataset("local/rlbench_test", root).num_episodes == 2


def test_rlbench_variation_layout_is_read_with_its_variations(tmp_path):
    """RLBench's own layout, <task>/variationK/episodes/episodeN: the same episode number in two variations is two
    episodes, and a variation_number.pkl that disagrees with its folder is refused."""
    from conversion.reader import open_dataset

    task = tmp_path / "open_drawer"
    write_episode(task / "variation0" / "episodes" / "episode0", variation=0)
    write_episode(task / "variation2" / "episodes" / "episode0", variation=2, box=(0.25, 0.0, 0.9))
    sources = find_episodes(task)
    assert [(s.variation_folder, s.index) for s in sources] == [(0, 0), (2, 0)]
    root = tmp_path / "ds"
    assert run_import(task, root, "--frames", "keyframes", "--every", "5") == 0
    ds = open_dataset("local/rlbench_test", root)
    labels = {(int(ds[i][schema.EPISODE_VARIATION_KEY]), int(ds[i][schema.EPISODE_SOURCE_INDEX_KEY])) for i in range(len(ds))}
    assert labels == {(0, 0), (2, 0)} and {ds[i]["task"] for i in range(len(ds))} == {
        "open the drawer number 0", "open the drawer number 2"}
    (task / "variation2" / "episodes" / "episode0" / "variation_number.pkl").write_bytes(pickle.dumps(1))
    with pytest.raises(RLBenchFormatError, match="variation2/episode0: variation_number.pkl says 1, its folder says 2"):
        load_episode(find_episodes(task)[1], list(CAMERAS))


def _break(src: Path, how: str) -> str:
    """Damage episode1 of `src` one way; returns what the error must name."""
    ep = src / "episode1"
    if how == "missing_png":
        (ep / "wrist_depth" / "7.png").unlink()
        return r"episode episode1: .*wrist_depth holds 9 files for the pickle's 10 frames; missing \['7.png'\]"
    if how == "extra_frame":
        Image.fromarray(np.zeros((32, 32, 3), np.uint8)).save(ep / "front_rgb" / "10.png")
        return r"episode episode1: .*front_rgb holds 11 files for the pickle's 10 frames; unexpected \['10.png'\]"
    if how == "depth_mode":
        Image.fromarray(np.zeros((24, 40), np.uint8)).save(ep / "wrist_depth" / "2.png")
        return r"episode episode1, frame 2: .*wrist_depth/2.png is a L PNG"
    if how == "nan_pose":
        demo = load_restricted(ep / "low_dim_obs.pkl", __import__("conversion.rlbench_format").rlbench_format.ALLOWED_GLOBALS)
        demo._observations[5].gripper_pose[0] = np.nan
        _repickle(ep / "low_dim_obs.pkl", demo)
        return r"episode episode1, frame 5: gripper_pose holds non-finite values"
    if how == "unknown_global":
        (ep / "variation_descriptions.pkl").write_bytes(pickle.dumps([Path("x")]))
        return r"episode episode1: .*variation_descriptions.pkl: refused to load the global pathlib"
    raise ValueError(how)


def _repickle(path: Path, demo) -> None:
    """Write a loaded demo back under RLBench's class names."""
    from rlbench_episode import _Modules

    with _Modules() as mods:
        def convert(obj, cls):
            out = cls()
            out.__dict__.update(obj.__dict__)
            return out
        new = convert(demo, mods["rlbench.demo"].Demo)
        new._observations = [convert(o, mods["rlbench.backend.observation"].Observation) for o in demo._observations]
        path.write_bytes(pickle.dumps(new))


@pytest.mark.parametrize("how", ["missing_png", "extra_frame", "depth_mode", "nan_pose", "unknown_global"])
def test_bad_input_names_episode_frame_and_file_and_writes_nothing(episodes, tmp_path, capsys, how):
    import re

    message = _break(episodes, how)
    root = tmp_path / "ds"
    assert run_import(episodes, root) == 2
    err = capsys.readouterr().err
    assert re.search(message, err), err
    from conversion.write_path import staging_dir

    assert not root.exists() and not staging_dir(root).exists()


def test_push_to_hub_is_lerobots_push_with_an_rlbench_card(episodes, tmp_path, monkeypatch):
    """--push-to-hub: one call of LeRobot's own push_to_hub (no network here), its card describing the import."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.datasets.utils import create_lerobot_dataset_card

    calls = []
    monkeypatch.setattr(LeRobotDataset, "push_to_hub", lambda self, **kw: calls.append((self.repo_id, kw)))
    root = tmp_path / "ds"
    assert run_import(episodes, root, "--frames", "keyframes", "--push-to-hub") == 0
    (repo_id, kw), = calls
    assert repo_id == "local/rlbench_test" and "rlbench" in kw["tags"] and "robosuite" not in kw["tags"]
    card = str(create_lerobot_dataset_card(dataset_info=LeRobotDataset(repo_id, root=root).meta.info, **kw))
    for text in ("RLBench demos as PerAct stores them", "cameras front 32x32, wrist 24x40", "episode.variation",
                 str(tuple(PERACT_SCENE_BOUNDS)), "Perceiver-Actor"):
        assert text in card, text


def test_a_camera_the_episode_lacks_is_named(episodes, tmp_path, capsys):
    assert rlbench.main(["--src", str(episodes), "--repo-id", "local/x", "--root", str(tmp_path / "ds"),
                         "--cameras", "front", "overhead"]) == 2
    assert "no camera 'overhead' (misc lacks overhead_camera_intrinsics); this episode has cameras ['front', " \
           "'wrist']" in capsys.readouterr().err
    assert rlbench.main(["--src", str(episodes), "--repo-id", "local/x", "--root", str(tmp_path / "ds"),
                         "--cameras", "top"]) == 2
    assert "--cameras ['top']: each must be one of" in capsys.readouterr().err


def test_imported_dataset_trains_and_acts_with_its_own_cameras_bounds_and_unit(episodes, tmp_path):
    """make_policy on the imported dataset, read in LeRobot's default unit (mm): the policy takes the two
    cameras of different sizes, PerAct's bounds and the unit from the metadata, and trains and acts."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    from lerobot_peract3d.configuration_peract3d import PerAct3DConfig
    from tiny_configs import TINY_POLICY

    root = tmp_path / "ds"
    assert run_import(episodes, root) == 0
    ds = LeRobotDataset("local/rlbench_test", root=root)
    cfg = PerAct3DConfig(**TINY_POLICY)
    policy = make_policy(cfg, ds_meta=ds.meta)
    assert (cfg.cameras, cfg.scene_bounds, cfg.depth_unit) == (list(CAMERAS), list(PERACT_SCENE_BOUNDS), "mm")
    pre, _ = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    batch = pre(next(iter(torch.utils.data.DataLoader(ds, batch_size=4, shuffle=True, num_workers=0))))
    loss, info = policy.forward(batch)
    loss.backward()
    assert torch.isfinite(loss) and info["occupied_patches_per_sample"] > 0
    policy.eval()
    assert policy.select_action(batch).shape == (4, schema.ACTION_DIM)
    # any RGB-D dataset with calibration pretrains the reconstruction: the import's actions are not read
    pretrain = make_policy(PerAct3DConfig(**TINY_POLICY, objective="pretrain"), ds_meta=ds.meta)
    loss, info = pretrain.forward({k: v for k, v in batch.items() if k != schema.ACTION_KEY})
    assert torch.isfinite(loss) and info["occupancy"] > 0 and "translation" not in info


# ---------------------------------------------------------------- PerAct's own demos (../shared)
@shared_rlbench
def test_shared_demos_match_the_readme():
    """Frames, variations, instructions and PerAct's keyframes of the three real demos, as its README lists."""
    sources = find_episodes(SHARED)
    assert [s.index for s in sources] == [0, 1, 2]
    for s in sources:
        ep = load_episode(s, PERACT_CAMERAS)
        variation, instruction, frames, keyframes = SHARED_EPISODES[s.index]
        assert (ep.variation, ep.descriptions[0], ep.num_frames) == (variation, instruction, frames)
        assert rlbench.keyframes_of(ep) == keyframes
        assert ep.image_sizes == {cam: (128, 128) for cam in PERACT_CAMERAS}


@shared_rlbench
def test_shared_demos_world_points_and_cameras_agree():
    """Real frames: the converted calibration gives the README formula's points, and in frame 0 the front and
    left-shoulder clouds' most common in-workspace height is the table top (z ~ 0.75 m)."""
    ep = load_episode(find_episodes(SHARED)[0], PERACT_CAMERAS)
    lo, hi = np.array(PERACT_SCENE_BOUNDS[:3]), np.array(PERACT_SCENE_BOUNDS[3:])
    for cam in ("front", "left_shoulder"):
        depth = ep.depth(cam, 0)[..., 0].astype(np.float64)
        k, t = ep.misc[0][f"{cam}_camera_intrinsics"], ep.misc[0][f"{cam}_camera_extrinsics"]
        ours = project_points(depth, k, t)
        np.testing.assert_allclose(ours, raw_world_points(depth, k, t), atol=1e-6)
        inside = ours[((ours >= lo) & (ours < hi)).all(-1)]
        counts, edges = np.histogram(inside[:, 2], bins=np.arange(0.6, 1.6, 0.01))
        assert abs(edges[np.argmax(counts)] + 0.005 - 0.75) < 0.02, cam


@shared_rlbench
@pytest.mark.slow
def test_shared_demos_import_and_inspect(tmp_path):
    """The three demos through the importer (PerAct's replay frames) and the inspector's picture of one frame."""
    from conversion import inspect
    from conversion.reader import open_dataset

    root = tmp_path / "rlbench_open_drawer"
    assert rlbench.main(["--src", str(SHARED), "--repo-id", "local/rlbench_open_drawer", "--root", str(root),
                         "--frames", "keyframes", "--every", "10"]) == 0
    ds = open_dataset("local/rlbench_open_drawer", root)
    assert ds.num_episodes == 3 and ds.num_frames == 15 + 14 + 14  # every 10th frame and the keyframes
    assert inspect.main([str(root), "--episode", "0", "--frame", "0", "--out", str(tmp_path / "view.png")]) == 0
    assert (tmp_path / "view.png").stat().st_size > 10_000
