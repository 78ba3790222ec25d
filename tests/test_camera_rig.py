"""Any RGB-D rig: a dataset with only the features the README's data contract asks for, two cameras of other
names and sizes than the recorder's, trained with the stock `lerobot-train` CLI and run by the saved policy."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from synthetic_scene import frame
from lerobot_peract3d import schema
from tiny_configs import TINY_POLICY

REPO = Path(__file__).resolve().parents[1]
RIG = {"top": ((0.3, 0.0, 2.0), (48, 64)), "hand": ((1.2, 0.3, 1.4), (32, 40))}  # name -> (eye, (H, W))
BOUNDS = (-0.4, -0.5, 0.7, 0.6, 0.5, 1.7)


def contract_features() -> dict:
    """The minimum a dataset needs: per camera RGB, depth (is_depth_map, depth_unit) and calibration; the state;
    the 9-D next-keyframe action with the scene bounds in its info."""
    feats = schema.camera_features({cam: size for cam, (_, size) in RIG.items()})
    feats[schema.STATE_KEY] = {"dtype": "float32", "shape": (schema.STATE_DIM,), "names": list(schema.STATE_NAMES)}
    feats[schema.ACTION_KEY] = {"dtype": "float32", "shape": (schema.ACTION_DIM,), "names": list(schema.ACTION_NAMES),
                                "info": {schema.SCENE_BOUNDS_INFO: list(BOUNDS)}}
    return feats


@pytest.fixture(scope="module")
def rig_dataset(tmp_path_factory) -> Path:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path_factory.mktemp("rig") / "two_cameras"
    feats = contract_features()
    ds = LeRobotDataset.create("local/two_cameras", fps=10, features=feats, root=root, robot_type="panda",
                               use_videos=False)
    for ep in range(2):
        for i in range(3):
            f = frame(box_centre=(0.1 + 0.05 * i, 0.05 * ep, 0.9), seed=10 * ep + i, cameras=RIG)
            ds.add_frame({k: v for k, v in f.items() if k in feats or k == "task"})
        ds.save_episode()
    ds.finalize()
    return root


def test_policy_fuses_the_rigs_cameras_at_their_own_sizes(rig_dataset):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    from lerobot_peract3d.configuration_peract3d import PerAct3DConfig
    from lerobot_peract3d.observation import batch_to_points

    ds = LeRobotDataset("local/two_cameras", root=rig_dataset, depth_output_unit="m")
    cfg = PerAct3DConfig(**TINY_POLICY)
    policy = make_policy(cfg, ds_meta=ds.meta)
    assert (cfg.cameras, cfg.scene_bounds, cfg.depth_unit) == (["top", "hand"], list(BOUNDS), "m")
    pre, _ = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    batch = pre(next(iter(torch.utils.data.DataLoader(ds, batch_size=2, num_workers=0))))
    obs = batch_to_points(batch, cfg)
    assert obs.points.shape == (2, 48 * 64 + 32 * 40, 3)
    # each camera's pixels land on the scene's table plane (z = 0.8) where they see it
    table = obs.valid & ((obs.points[..., 2] - 0.8).abs() < 2e-3)
    assert table[:, : 48 * 64].any() and table[:, 48 * 64:].any()
    policy.eval()
    assert policy.select_action(batch).shape == (2, schema.ACTION_DIM)
    # intrinsics are checked against each camera's own size: the top camera's K on the hand camera's images
    bad = dict(batch)
    bad[schema.intrinsics_key("hand")] = batch[schema.intrinsics_key("top")]
    with pytest.raises(ValueError, match="observation.hand_intrinsics has its principal point.*another image size"):
        policy.select_action(bad)


def test_undeclared_unit_or_bounds_is_refused_with_the_fix(rig_dataset, tmp_path):
    """A depth feature without `depth_unit`, or an action without `scene_bounds`: an error that names the key
    and says how to declare it, never a guess."""
    import shutil

    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_policy

    from lerobot_peract3d.configuration_peract3d import PerAct3DConfig
    from lerobot_peract3d.dataset_contract import DatasetContractError

    for drop, message in ((("features", schema.depth_key("hand"), "info", "depth_unit"),
                           r"observation.images.hand_depth declares no depth unit: set features\['observation.images."
                           r"hand_depth'\]\['info'\]\['depth_unit'\]"),
                          (("features", schema.ACTION_KEY, "info", schema.SCENE_BOUNDS_INFO),
                           r"the dataset records no scene bounds.*--policy.scene_bounds")):
        root = tmp_path / drop[1]
        shutil.copytree(rig_dataset, root)
        info = json.loads((root / "meta" / "info.json").read_text())
        del info[drop[0]][drop[1]][drop[2]][drop[3]]
        (root / "meta" / "info.json").write_text(json.dumps(info))
        ds = LeRobotDataset("local/two_cameras", root=root, depth_output_unit="m")
        with pytest.raises(DatasetContractError, match=message):
            make_policy(PerAct3DConfig(**TINY_POLICY), ds_meta=ds.meta)
    # bounds given on the command line stand in for the dataset's
    cfg = PerAct3DConfig(**TINY_POLICY, scene_bounds=list(BOUNDS))
    make_policy(cfg, ds_meta=LeRobotDataset("local/two_cameras", root=root, depth_output_unit="m").meta)
    assert cfg.scene_bounds == list(BOUNDS)
    # but bounds other than those a dataset records (a checkpoint of another world, say) are refused
    other = [b + 0.5 for b in BOUNDS]
    with pytest.raises(DatasetContractError, match=r"scene_bounds=\[.*but the dataset records .*another world"):
        make_policy(PerAct3DConfig(**TINY_POLICY, scene_bounds=other),
                    ds_meta=LeRobotDataset("local/two_cameras", root=rig_dataset, depth_output_unit="m").meta)


@pytest.mark.slow
def test_stock_lerobot_train_trains_on_the_rig(rig_dataset, tmp_path):
    """`lerobot-train --policy.type=peract3d --dataset.root=...`, nothing else about cameras, bounds or units:
    the saved policy names the rig's cameras and the millimetres LeRobot's reader returns by default."""
    from lerobot_peract3d.modeling_peract3d import PerAct3DPolicy

    out = tmp_path / "run"
    tiny = [f"--policy.{k}={v}" for k, v in TINY_POLICY.items()]
    env = dict(os.environ, HF_HUB_OFFLINE="1", OMP_NUM_THREADS="1")
    res = subprocess.run([str(Path(sys.executable).with_name("lerobot-train")), "--policy.type=peract3d",
                          "--policy.push_to_hub=false", f"--dataset.root={rig_dataset}",
                          "--dataset.repo_id=local/two_cameras", "--dataset.video_backend=pyav", *tiny, "--steps=2",
                          "--batch_size=2", "--num_workers=0", "--save_freq=2", "--log_freq=1", f"--output_dir={out}",
                          "--wandb.enable=false"], cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    saved = json.loads((ckpt / "config.json").read_text())
    assert (saved["cameras"], saved["scene_bounds"], saved["depth_unit"]) == (["top", "hand"], list(BOUNDS), "mm")
    policy = PerAct3DPolicy.from_pretrained(ckpt)
    f = frame(cameras=RIG)
    batch = {k: torch.from_numpy(np.asarray(v))[None] for k, v in f.items() if k != "task"}
    for cam in RIG:
        batch[schema.rgb_key(cam)] = batch[schema.rgb_key(cam)].permute(0, 3, 1, 2)
        batch[schema.depth_key(cam)] = batch[schema.depth_key(cam)].permute(0, 3, 1, 2) * 1000.0  # mm, as trained
    batch["task"] = [f["task"]]
    assert torch.isfinite(policy.select_action(batch)).all()
