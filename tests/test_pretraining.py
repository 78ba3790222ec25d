"""Self-supervised pretraining: unlabeled datasets (the recorder's --unlabeled, declared without any action), the
"pretrain" objective (reconstruction alone, refused actions), and fine-tuning a pretrained checkpoint through
LeRobot's own --policy.path, with the mismatches it refuses."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from synthetic_scene import frame

from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_policy

from conversion import record
from conversion.dataset_format import check_schema, dataset_metadata, dataset_problems
from lerobot_peract3d import schema
from lerobot_peract3d.configuration_peract3d import PerAct3DConfig
from lerobot_peract3d.dataset_contract import DatasetContractError
from tiny_configs import RECORDED_REPO, TINY_POLICY

REPO = Path(__file__).resolve().parents[1]
LEROBOT_TRAIN = Path(sys.executable).with_name("lerobot-train")
UNLABELED_REPO = "local/test_unlabeled"
ACTION_PARTS = ("action_mlp", "offset_head", "local_decoder")  # what only the action losses train


@pytest.fixture(scope="module")
def synthetic_unlabeled(tmp_path_factory):
    """The synthetic box scene as an unlabeled dataset: frames without any action or keyframe column."""
    root = tmp_path_factory.mktemp("unlabeled") / "synthetic"
    features = schema.dataset_features(frames=schema.UNLABELED_FRAMES)
    ds = LeRobotDataset.create(UNLABELED_REPO, fps=schema.FPS, features=features, root=root, robot_type="panda",
                               use_videos=False)
    for i in range(4):
        f = frame(box_centre=(0.1 + 0.05 * i, 0.0, 0.9), seed=i)
        ds.add_frame({k: v for k, v in f.items() if k in features or k == "task"})
    ds.save_episode()
    ds.finalize()
    return LeRobotDataset(UNLABELED_REPO, root=root, depth_output_unit="m")


def _batch(ds, n=4):
    return next(iter(torch.utils.data.DataLoader(ds, batch_size=n, shuffle=False, num_workers=0)))


def test_unlabeled_features_hold_no_action():
    labeled, unlabeled = schema.dataset_features(), schema.dataset_features(frames=schema.UNLABELED_FRAMES)
    assert not set(unlabeled) & {schema.ACTION_KEY, schema.IS_KEYFRAME_KEY, schema.NEXT_KEYFRAME_KEY,
                                 schema.CONTROLLER_KEY}
    assert set(unlabeled) == set(labeled) - {schema.ACTION_KEY, schema.IS_KEYFRAME_KEY, schema.NEXT_KEYFRAME_KEY,
                                             schema.CONTROLLER_KEY}
    info = unlabeled[schema.STATE_KEY]["info"]
    assert info[schema.LABELS_INFO] == "none" and info[schema.SCENE_BOUNDS_INFO] == list(schema.WORKSPACE_BOUNDS)
    assert schema.is_labeled(labeled) and not schema.is_labeled(unlabeled)


def test_pretraining_learns_reconstruction_only_and_actions_are_refused(synthetic_unlabeled):
    ds = synthetic_unlabeled
    with pytest.raises(DatasetContractError, match=r"unlabeled .*no 'action' feature.*--policy.objective=pretrain"):
        make_policy(PerAct3DConfig(**TINY_POLICY), ds_meta=ds.meta)
    with pytest.raises(ValueError, match='objective="pretrain" trains the reconstruction alone'):
        PerAct3DConfig(**TINY_POLICY, objective="pretrain", reconstruction="none")

    torch.manual_seed(0)
    policy = make_policy(PerAct3DConfig(**TINY_POLICY, objective="pretrain"), ds_meta=ds.meta)
    assert policy.config.scene_bounds == list(schema.WORKSPACE_BOUNDS)  # from the state feature's info
    policy.train()
    batch = _batch(ds)
    assert schema.ACTION_KEY not in batch
    loss, info = policy(batch)
    assert set(info) >= {"occupancy", "rgb", "patch_occupancy_iou", "voxel_occupancy_iou"}
    assert not any(k in info for k in ("translation", "rotation", "gripper", "collision"))
    assert torch.isfinite(loss) and loss > 0
    loss.backward()
    for name, p in policy.model.named_parameters():
        if name.startswith(ACTION_PARTS):
            assert p.grad is None, name  # no action head learns
    for name in ("patch_embed.weight", "latents", "occupancy_head.weight", "rgb_head.weight", "coarse_head.weight"):
        assert policy.model.get_parameter(name).grad.abs().sum() > 0, name
    policy.eval()
    with pytest.raises(RuntimeError, match=r"pretrained.*Fine-tune it.*--policy.objective=policy"):
        policy.select_action(batch)


def _train(*args: str) -> None:
    env = dict(os.environ, HF_HUB_OFFLINE="1", OMP_NUM_THREADS="1", MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    res = subprocess.run([str(LEROBOT_TRAIN), *args], cwd=REPO, env=env, capture_output=True, text=True, timeout=240)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]


@pytest.fixture(scope="module")
def unlabeled_dataset(tmp_path_factory):
    """A real unlabeled recording: 2 cabinet placements, the arm at 2 sampled poses in each (6 frames)."""
    root = tmp_path_factory.mktemp("recorded_unlabeled") / "unlabeled"
    argv = ["--unlabeled", "--poses", "2", "--repo-id", UNLABELED_REPO, "--root", str(root), "--episodes", "2",
            "--seed", "20000"]
    assert record.main(argv) == 0
    return root


@pytest.mark.slow
def test_recorder_writes_unlabeled_placements(unlabeled_dataset, tmp_path, capsys):
    root = unlabeled_dataset
    check_schema(root)
    assert dataset_problems(root) == []
    info = json.loads((root / "meta" / "info.json").read_text())
    assert not schema.is_labeled(info["features"]) and info["total_frames"] == 6 and info["total_episodes"] == 2
    meta = dataset_metadata(root)
    assert meta["frames"] == schema.UNLABELED_FRAMES and meta["poses_per_scene"] == 2
    bare = tmp_path / "bare"  # as LeRobot's tools leave it: without our metadata file, from the features alone
    shutil.copytree(root, bare)
    (bare / schema.METADATA_FILE).unlink()
    assert dataset_metadata(bare)["frames"] == schema.UNLABELED_FRAMES
    check_schema(bare)

    ds = LeRobotDataset(UNLABELED_REPO, root=root, depth_output_unit="m")
    rows = [ds[i] for i in range(len(ds))]
    for episode in (0, 1):
        mine = [r for r in rows if int(r["episode_index"]) == episode]
        pos = np.stack([r[schema.STATE_KEY][:3].numpy() for r in mine])
        assert len(mine) == 3 and (np.linalg.norm(np.diff(pos, axis=0), axis=1) > 0.01).all()  # the arm moved
        times = [float(r[schema.SIM_TIME_KEY]) for r in mine]
        assert times == sorted(times) and times[0] < times[-1]
        assert mine[0]["task"].startswith("open the ")  # the scene's instruction
        depth = mine[0][schema.depth_key("front")]
        assert torch.isfinite(depth).all() and (depth > 0).float().mean() > 0.5
    seeds = {int(r[schema.EPISODE_SEED_KEY]) for r in rows}
    assert seeds == {20000, 20001}
    from conversion import inspect

    assert inspect.main([str(root), "--episode", "1", "--frame", "2", "--out", str(tmp_path / "view.png")]) == 0
    assert (tmp_path / "view.png").stat().st_size > 0

    # the recorder refuses what an unlabeled recording cannot be, and a resume with other poses
    assert record.main(["--unlabeled", "--frames", "keyframes", "--repo-id", "local/x", "--root",
                        str(tmp_path / "x"), "--episodes", "1"]) == 2
    assert "--unlabeled keeps one frame per pose" in capsys.readouterr().err
    assert record.main(["--unlabeled", "--poses", "3", "--repo-id", UNLABELED_REPO, "--root", str(root),
                        "--episodes", "1", "--resume"]) == 2
    err = capsys.readouterr().err
    assert "poses_per_scene" in err and "--poses" in err


@pytest.mark.slow
def test_pretrain_then_finetune_through_lerobot_train(unlabeled_dataset, recorded_dataset, tmp_path):
    tiny = [f"--policy.{k}={v}" for k, v in TINY_POLICY.items()]
    pre_dir, ft_dir = tmp_path / "pretrain", tmp_path / "finetune"
    _train("--config_path=configs/pretrain_drawer.json", f"--dataset.root={unlabeled_dataset}",
           f"--dataset.repo_id={UNLABELED_REPO}", "--batch_size=2", "--steps=2", "--save_freq=2",
           f"--output_dir={pre_dir}", *tiny)
    pretrained = pre_dir / "checkpoints" / "last" / "pretrained_model"
    assert json.loads((pretrained / "config.json").read_text())["objective"] == "pretrain"

    # LeRobot's fine-tuning path starts from every pretrained weight; the grid and cameras are the checkpoint's
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata(RECORDED_REPO, root=recorded_dataset)

    def from_pretrained(**overrides):
        cfg = PreTrainedConfig.from_pretrained(pretrained, cli_overrides=[f"--{k}={v}" for k, v in overrides.items()])
        cfg.pretrained_path = pretrained
        return make_policy(cfg, ds_meta=meta)

    policy = from_pretrained(objective="policy")
    weights = load_file(pretrained / "model.safetensors")
    state = policy.state_dict()
    assert state.keys() == weights.keys() and all(torch.equal(state[k], v) for k, v in weights.items())
    assert policy.config.instructions == sorted(str(t) for t in meta.tasks.index)  # the new dataset's
    with pytest.raises(ValueError, match="does not match its config.json"):
        from_pretrained(objective="policy", voxel_size=50)  # another grid: the weights do not fit
    with pytest.raises(ValueError, match=r"missing from the dataset.*--policy.cameras"):
        from_pretrained(objective="policy", cameras='["front","overhead"]')
    assert from_pretrained(objective="policy", cameras='["front","wrist"]').config.cameras == ["front", "wrist"]
    with pytest.raises(DatasetContractError, match="scene_bounds=.*but the dataset records"):
        from_pretrained(objective="policy", scene_bounds="[-0.3,-0.5,0.75,0.7,0.5,1.75]")

    _train("--config_path=configs/masked_reconstruction.json", f"--policy.path={pretrained}",
           "--policy.objective=policy", f"--dataset.root={recorded_dataset}", f"--dataset.repo_id={RECORDED_REPO}",
           "--batch_size=2", "--steps=2", "--save_freq=2", f"--output_dir={ft_dir}")
    tuned = ft_dir / "checkpoints" / "last" / "pretrained_model"
    config = json.loads((tuned / "config.json").read_text())
    assert config["objective"] == "policy" and config["voxel_size"] == TINY_POLICY["voxel_size"]
    from lerobot_peract3d.modeling_peract3d import PerAct3DPolicy

    fine = PerAct3DPolicy.from_pretrained(tuned).eval()
    ds = LeRobotDataset(RECORDED_REPO, root=recorded_dataset, depth_output_unit="m")
    action = fine.select_action(torch.utils.data.default_collate([ds[0]]))
    assert action.shape == (1, schema.ACTION_DIM) and torch.isfinite(action).all()
    assert any(not torch.equal(v, weights[k]) for k, v in load_file(tuned / "model.safetensors").items())


def test_libero_setting_reads_the_pretrained_row_per_demo_count_only_when_every_seed_ran(tmp_path):
    """benchmarks.pretraining_libero reads benchmarks.libero's per-demo-count reports: pretrained - masked and
    pretrained - PerAct over the paired episodes, "partial" until the three rows have every seed, and the target
    (a gain over the masked row at 1 demo a task) only from a complete count."""
    from benchmarks import libero, pretraining_libero

    def cell(row, seed, wins):
        eps = [{"task_name": "t", "init_state": i, "seed": None, "success": i in wins, "success_after_limit": False,
                "success_step": 100 if i in wins else None} for i in range(10)]
        return {"row": row, "seed": seed, "train_seconds": 1.0, "steps": {5: {"eval_seconds": 1.0, "per_task": {"t": eps}}}}

    args = pretraining_libero.parse_args(["--out", str(tmp_path), "--demos", "1", "--steps", "5", "--seeds", "1000",
                                          "1001", "--report", str(tmp_path / "report")])
    grid = libero.parse_args(pretraining_libero.grid_args(args, 1, tmp_path / "pre", report_only=True))
    assert grid.rows == list(pretraining_libero.ROWS) and grid.episodes == 10 and grid.steps == 5

    def report(cells):
        libero.write_report(cells, grid, 0.0)
        return pretraining_libero.reading(args)

    # seed 1000 alone: the differences are there, the reading waits
    one = [cell("pretrained", 1000, set(range(8))), cell("masked", 1000, {0, 1}), cell("PerAct", 1000, {0, 1, 2})]
    r = report(one)["demos"]["1"]
    assert not r["complete"] and r["pretrained_minus"]["masked"]["mean_points"] == 60.0
    assert r["pretrained_minus"]["masked"]["reading"] == "partial" and report(one)["target_met"] is None
    # both seeds, the pretrained row ahead on every pair of both: helps, target met
    both = one + [cell("pretrained", 1001, set(range(9))), cell("masked", 1001, {3}), cell("PerAct", 1001, {4})]
    read = report(both)
    r = read["demos"]["1"]
    assert r["complete"] and r["pretrained_minus"]["masked"]["reading"] == "helps"
    assert r["pretrained_minus"]["PerAct"]["ci95"][0] > 0 and read["target_met"] is True
    assert r["mean_pct"] == {"pretrained": 85.0, "masked": 15.0, "PerAct": 20.0}
    md = pretraining_libero.markdown({"steps": 5, "seeds": [1000, 1001], "episodes": 10, "pretraining": {},
                                      "reading": read})
    assert "| 1 | 85.0 % | 15.0 % | 20.0 % | +70.0" in md and "Target" in md and ": met." in md
