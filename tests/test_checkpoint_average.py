"""`python -m lerobot_peract3d.checkpoint_average` on a real lerobot-train run of a tiny policy (~15 s): the folder
it writes holds the mean of the checkpoints' weights and loads as a policy; checkpoints of different
trainings, too few checkpoints and an existing folder are refused by name."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file

from lerobot_peract3d.checkpoint_average import AverageError, average, main, saved_steps, tail_steps
from tiny_configs import RECORDED_REPO, TINY_POLICY

REPO = Path(__file__).resolve().parents[1]
LEROBOT_TRAIN = Path(sys.executable).with_name("lerobot-train")


@pytest.fixture(scope="module")
def tiny_run(recorded_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("average") / "run"
    tiny = [f"--policy.{k}={v}" for k, v in TINY_POLICY.items()]
    env = dict(os.environ, HF_HUB_OFFLINE="1", OMP_NUM_THREADS="1", MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    res = subprocess.run([str(LEROBOT_TRAIN), "--config_path=configs/masked_reconstruction.json",
                          f"--dataset.root={recorded_dataset}", f"--dataset.repo_id={RECORDED_REPO}", "--batch_size=2",
                          "--steps=6", "--save_freq=2", f"--output_dir={out}", *tiny],
                         cwd=REPO, env=env, capture_output=True, text=True, timeout=240)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    return out


def test_tail_is_the_last_forty_percent_of_the_run():
    assert tail_steps(list(range(250, 2501, 250))) == [1500, 1750, 2000, 2250, 2500]
    assert tail_steps([1250, 2500]) == [2500]


def test_average_is_the_mean_of_the_weights_and_loads_as_a_policy(tiny_run, recorded_dataset, tmp_path):
    from lerobot_peract3d.modeling_peract3d import PerAct3DPolicy

    assert saved_steps(tiny_run) == [2, 4, 6]
    assert main([str(tiny_run), "--steps", "4", "6"]) == 0
    out = tiny_run / "checkpoints" / "average_000004-000006" / "pretrained_model"
    mean = load_file(out / "model.safetensors")
    w4, w6 = (load_file(tiny_run / "checkpoints" / f"{s:06d}" / "pretrained_model" / "model.safetensors")
              for s in (4, 6))
    assert mean.keys() == w6.keys()
    moved = [k for k in w6 if not torch.equal(w4[k], w6[k])]
    assert moved  # the run trained between the checkpoints, so the mean is neither of them
    for k in w6:
        torch.testing.assert_close(mean[k], (w4[k].double() + w6[k].double()).div(2).to(w6[k].dtype), rtol=0, atol=1e-7)
    with safe_open(out / "model.safetensors", "pt") as f:
        assert json.loads(f.metadata()["averaged_steps"]) == [4, 6]
    last = tiny_run / "checkpoints" / "000006" / "pretrained_model"
    copied = {p.name for p in last.iterdir()}
    assert {p.name for p in out.iterdir()} == copied  # config, processors and their statistics come along
    assert (out / "config.json").read_text() == (last / "config.json").read_text()

    policy = PerAct3DPolicy.from_pretrained(out)
    for k, v in policy.state_dict().items():
        if k in mean:
            assert torch.equal(v, mean[k]), k
    assert not any(p.name.startswith(".average-") for p in out.parents[1].iterdir())

    with pytest.raises(AverageError, match="exists"):
        average(tiny_run, [4, 6])


def test_bad_inputs_are_refused_by_name(tiny_run, tmp_path):
    with pytest.raises(AverageError, match="1 checkpoint"):
        average(tiny_run, [6])
    with pytest.raises(AverageError, match="000008.*not found"):
        average(tiny_run, [6, 8], tmp_path / "x")
    other = tmp_path / "other"
    (other / "checkpoints").mkdir(parents=True)
    for s in (2, 6):
        src = tiny_run / "checkpoints" / f"{s:06d}" / "pretrained_model"
        dst = other / "checkpoints" / f"{s:06d}" / "pretrained_model"
        dst.mkdir(parents=True)
        for p in src.iterdir():
            (dst / p.name).write_bytes(p.read_bytes())
    config = other / "checkpoints" / "000002" / "pretrained_model" / "config.json"
    config.write_text(json.dumps({**json.loads(config.read_text()), "voxel_size": 20}))
    with pytest.raises(AverageError, match=r"000002/pretrained_model/config.json differs .*voxel_size"):
        average(other, [2, 6])
    # the default: too few checkpoints in the run's tail, with the flag that saves more
    assert main([str(other)]) == 2
    assert main([str(tmp_path / "missing")]) == 2


def test_libero_benchmark_evaluates_the_tail_average_it_writes_once(tiny_run, tmp_path):
    """benchmarks.libero --checkpoint tail_average: the policy it evaluates is the mean of the run's last 40 %, in
    the folder checkpoint_average writes, reused (not rewritten) when the benchmark resumes."""
    import shutil

    from benchmarks import libero

    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    for s in saved_steps(tiny_run):
        shutil.copytree(tiny_run / "checkpoints" / f"{s:06d}", run / "checkpoints" / f"{s:06d}")
    folder = libero.tail_average(run)
    assert folder == run / "checkpoints" / "average_000004-000006" / "pretrained_model"
    expected = load_file(average(run, [4, 6], tmp_path / "expected") / "model.safetensors")
    got = load_file(folder / "model.safetensors")
    assert got.keys() == expected.keys() and all(torch.equal(got[k], expected[k]) for k in got)
    written = (folder / "model.safetensors").stat().st_mtime_ns
    assert libero.tail_average(run) == folder and (folder / "model.safetensors").stat().st_mtime_ns == written

    args = libero.parse_args(["--demos", "1", "--steps", "6000", "--checkpoint", "tail_average", "--validate"])
    assert libero.eval_folder_name(args, 6000) == "validation_1000_006000_tail_average"
    assert libero.eval_folder_name(libero.parse_args(["--demos", "1"]), 6000) == "eval"
    for bad in (["--steps", "6005"], ["--checkpoint-steps", "3000"]):
        with pytest.raises(SystemExit):
            libero.parse_args(["--demos", "1", "--checkpoint", "tail_average", *bad])
