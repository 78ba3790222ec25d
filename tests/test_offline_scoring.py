"""The offline keyframe scores (`benchmarks.generalization --checkpoint`): any world's recorded demos, per task."""

import json

import numpy as np
import torch
from tiny_configs import RECORDED_REPO, TINY_POLICY

from benchmarks.common import keyframe_rows
from benchmarks.generalization import main, summarize, training_targets
from conversion.reader import open_dataset
from lerobot_peract3d.configuration_peract3d import PerAct3DConfig
from lerobot_peract3d.modeling_peract3d import PerAct3DPolicy


def test_training_targets_are_the_keyframe_rows_actions_by_task_and_step(recorded_dataset):
    ds = open_dataset(RECORDED_REPO, recorded_dataset)
    targets = training_targets(ds)
    expected: dict = {}
    for i, k in keyframe_rows(ds):
        row = ds[i]
        expected.setdefault((row["task"], k), []).append(row["action"][:3].numpy())
    assert targets.keys() == expected.keys() and len(targets) > 2
    for key, positions in expected.items():
        np.testing.assert_array_equal(targets[key], np.stack(positions))
    assert len({task for task, _ in targets}) > 1  # its demos open different drawers
    pooled = training_targets(ds, per_task=False)  # every instruction's positions under (None, step)
    assert {k for _, k in pooled} == {k for _, k in targets}
    for k in {k for _, k in targets}:
        mine = [i for i, step in keyframe_rows(ds) if step == k]
        np.testing.assert_array_equal(pooled[(None, k)], np.stack([ds[i]["action"][:3].numpy() for i in mine]))


def test_a_checkpoint_is_scored_on_demos_given_by_path(recorded_dataset, tmp_path):
    torch.manual_seed(0)
    PerAct3DPolicy(PerAct3DConfig(**TINY_POLICY)).save_pretrained(tmp_path / "ckpt")
    out = tmp_path / "scores.json"
    assert main(["--checkpoint", str(tmp_path / "ckpt"), "--train-data", str(recorded_dataset), "--validation-data",
                 str(recorded_dataset), "--json", str(out)]) == 0
    scores = json.loads(out.read_text())
    ds = open_dataset(RECORDED_REPO, recorded_dataset)
    assert scores["all"]["n"] == len(keyframe_rows(ds))
    # scored on its own training demos, every prediction has training targets of its task and step to lie near
    assert np.isfinite(scores["all"]["to_training_cm_median"])
    assert sum(t["n"] for t in scores["per_task"].values()) == scores["all"]["n"]
    assert "pregrasp" in scores["per_step"]  # the drawer expert's keyframe names


def test_the_summary_splits_a_multi_task_set_by_task():
    def error(task, step, cm):
        return {"task": task, "step": step, "position_cm": cm, "rotation_deg": 1.0, "gripper_ok": True,
                "to_training_cm": 0.5}

    errors = [error("open the drawer", 0, 1.0), error("open the drawer", 1, 3.0), error("put the bowl", 0, 5.0)]
    summary = summarize(errors)
    assert summary["per_task"]["open the drawer"]["n"] == 2 and summary["per_task"]["put the bowl"]["n"] == 1
    assert summary["per_task"]["put the bowl"]["position_cm_median"] == 5.0
    assert set(summary["per_step"]) == {"step0", "step1"}  # the drawer expert's names only for drawer tasks
    assert summary["per_step"]["step0"]["n"] == 2
