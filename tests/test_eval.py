"""Evaluation: lerobot-eval and in-training eval in the cabinet world, seeds, and the Table I arithmetic."""

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks.common import check_demo_drawers, check_trained_with, evaluate, training_recipe, wilson
from benchmarks.table1 import markdown
from lerobot_peract3d import schema
from processes import kill_tree
from tiny_configs import RECORDED_REPO, RECORDED_SEEDS

BIN = Path(sys.executable).parent
TINY_CLI = ["--policy.voxel_size=40", "--policy.num_latents=16", "--policy.latent_dim=32", "--policy.token_dim=32",
            "--policy.self_attn_layers=1", "--policy.head_hidden_dim=64"]


def test_wilson_interval():
    lo, hi = wilson(6, 10)
    assert round(lo) == 31 and round(hi) == 83  # the figure quoted for the paper's 6/10 cells
    assert wilson(0, 25)[0] == 0.0 and wilson(25, 25)[1] == 100.0
    lo, hi = wilson(20, 25)
    assert lo < 80 < hi


def test_markdown_table_layout():
    cells = {c: {"pc_success": 50.0, "wilson95": [20.0, 80.0], "paper": 60, "episodes": 4} for c in ("a", "b")}
    table = markdown({"PerAct": {"cells": cells}}, ["a", "b"])
    assert "| model | a | b | average |" in table
    assert "50 [20–80] (paper 60)" in table and "50.0 (paper 60.0)" in table


def test_train_with_in_training_eval_then_lerobot_eval(recorded_dataset, tmp_path):
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    out = tmp_path / "train"
    train = [str(BIN / "lerobot-train"), "--policy.type=peract3d", *TINY_CLI, f"--dataset.repo_id={RECORDED_REPO}",
             f"--dataset.root={recorded_dataset}", "--policy.device=cpu",  # LeRobot's default depth unit (mm)
             "--policy.push_to_hub=false", "--wandb.enable=false", "--steps=2", "--batch_size=2", "--num_workers=0",
             "--save_freq=2", f"--output_dir={out}", "--env.type=robosuite_drawer", "--env_eval_freq=2",
             "--eval.n_episodes=1", "--eval.batch_size=1", "--env.episode_length=2"]
    r = subprocess.run(train, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "Suite overall aggregated" in r.stdout + r.stderr
    assert list((out / "eval").glob("videos_step_000002/*/eval_episode_0.mp4"))
    ev = tmp_path / "eval"
    cmd = [str(BIN / "lerobot-eval"), f"--policy.path={out}/checkpoints/last/pretrained_model",
           "--env.type=robosuite_drawer", "--env.task=small_body", "--env.episode_length=2", "--eval.n_episodes=1",
           "--eval.batch_size=1", "--policy.device=cpu", f"--output_dir={ev}"]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    info = json.loads((ev / "eval_info.json").read_text())
    successes = info["per_task"][0]["metrics"]["successes"]  # our env's per-episode verdict, aggregated by LeRobot
    assert len(successes) == 1 and info["overall"]["pc_success"] == 100.0 * bool(successes[0])

    # the closed-loop validation tool on the same checkpoint: lerobot-eval on the validation seeds' poses
    from benchmarks import closed_loop_validation
    from benchmarks.common import VALIDATION_SEED

    val = tmp_path / "validation"
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    assert closed_loop_validation.main([str(ckpt), "--episodes", "1", "--conditions", "open_drawer", "--out",
                                        str(val), "--json", str(val / "results.json"),
                                        "--policy-arg", "inference_shifts=1"]) == 0
    result = json.loads((val / "results.json").read_text())
    (cell,) = result["results"][str(ckpt)]["cells"].values()
    assert cell["episodes"] == 1 and result["seed"] == VALIDATION_SEED
    # seed 1000 draws the top drawer: the per-drawer split holds that one episode
    assert result["results"][str(ckpt)]["per_drawer"] == {"top": {"successes": cell["successes"], "episodes": 1}}
    with pytest.raises(SystemExit):  # training seeds are no validation seeds
        closed_loop_validation.main([str(ckpt), "--first-seed", "5", "--episodes", "1", "--out", str(val)])
    assert result["policy_args"] == ["inference_shifts=1"]
    log = next(val.glob("*/open_drawer.log")).read_text()
    assert f"'seed': {VALIDATION_SEED}," in log and "'seed_offset': 0," in log  # lerobot-eval's config: not eval seeds
    assert "'inference_shifts': 1," in log  # the override (the default is 3) reached the policy lerobot-eval built
    # a finished evaluation is reused only with the policy args it ran with
    folder = next(val.glob("*/open_drawer"))
    assert evaluate(ckpt, "open_drawer", 1, folder, seed=VALIDATION_SEED, policy_args=("inference_shifts=1",)) == [
        cell["successes"] == 1]
    with pytest.raises(RuntimeError, match=r"policy args \['inference_shifts=1'\], not \[\]"):
        evaluate(ckpt, "open_drawer", 1, folder, seed=VALIDATION_SEED)
    # the offline scorer parses the same overrides the same way
    from benchmarks.common import load_policy

    assert load_policy(ckpt, ("inference_shifts=1",)).config.inference_shifts == 1
    assert load_policy(ckpt).config.inference_shifts == 3
    with pytest.raises(ValueError, match=r"inference_shifts=2.*must be one of \(1, 3, 5\)"):
        load_policy(ckpt, ("inference_shifts=2",))


@pytest.mark.slow
def test_seed_offset_replays_training_episodes_and_eval_seeds_are_apart():
    from lerobot_peract3d.sim.drawer.env import DrawerKeyframeEnv
    from lerobot_peract3d.sim.drawer.world import draw_episode

    env = DrawerKeyframeEnv(seed_offset=0)
    _, info = env.reset(seed=RECORDED_SEEDS[1])
    assert info["episode_seed"] == RECORDED_SEEDS[1] and env.world.episode == draw_episode(RECORDED_SEEDS[1])
    env.close()
    env = DrawerKeyframeEnv()
    _, info = env.reset(seed=RECORDED_SEEDS[1])
    assert info["episode_seed"] >= 100_000
    env.close()


def test_per_drawer_pools_conditions_by_the_drawer_each_seed_draws():
    from benchmarks.common import per_drawer
    from lerobot_peract3d.sim.drawer.world import draw_episode

    first = 101000
    ok = {"open_drawer": [True, False, True, True], "small_body": [False, False, True, True]}
    got = per_drawer(ok, first)
    want: dict[str, list[bool]] = {}
    for c, runs in ok.items():
        for i, s in enumerate(runs):
            want.setdefault(draw_episode(first + i, c).drawer, []).append(s)
    assert got == {d: {"successes": sum(v), "episodes": len(v)} for d, v in want.items()}
    assert sum(v["episodes"] for v in got.values()) == 8 and sum(v["successes"] for v in got.values()) == 5
    results = {"row": {"cells": {c: {"pc_success": 50.0, "wilson95": [10.0, 90.0], "paper": 0, "episodes": 4}
                                 for c in ok}, "per_drawer": got}}
    table = markdown(results, list(ok))
    assert "target drawer" in table and "| row | " + " | ".join(
        f"{got[d]['successes']}/{got[d]['episodes']}" if d in got else "-" for d in schema.DRAWERS) + " |" in table


def test_table1_refuses_demos_recorded_with_another_drawer_mode(recorded_dataset):
    """The session's demos (seeds 8, 9) were drawn with --drawer random: middle, top. --drawer cycle would give
    seed 8 the bottom drawer, so a table1 run that says cycle must not train on them."""
    check_demo_drawers(recorded_dataset, "random")
    with pytest.raises(RuntimeError, match=r"not --drawer cycle's \(seed: drawer \{8: 'middle'\}\)"):
        check_demo_drawers(recorded_dataset, "cycle")


def test_table1_reuses_a_training_only_if_it_ran_with_its_recipe(tmp_path, capsys):
    """A row trained with another recipe (no colour augmentation, other demos, an older policy config) must not be
    reported as this one; the configs are the ones lerobot-train's parser builds and LeRobot saves."""
    config_file = str(Path(__file__).parents[1] / "configs" / "masked_reconstruction.json")
    data = Path("data/open_drawer_cycle_keyframes")
    recipe = training_recipe(config_file, data, ["aug_color_prob=.25"])
    assert recipe.policy.aug_color_prob == 0.25 and recipe.dataset.root == str(data)
    checkpoint = tmp_path / "checkpoints" / "002500"
    model = checkpoint / "pretrained_model"
    model.mkdir(parents=True)
    recipe.policy._save_pretrained(model)
    recipe._save_pretrained(model)
    check_trained_with(checkpoint, recipe)
    with pytest.raises(RuntimeError, match=r"002500/pretrained_model/config.json was trained with "
                                           r"\{'aug_color_prob': 0.25\}, not this run's \{'aug_color_prob': 0.5\}"):
        check_trained_with(checkpoint, training_recipe(config_file, data, []))
    with pytest.raises(RuntimeError, match=r"train_config.json was trained on data/open_drawer_cycle_keyframes, "
                                           r"not --data data/open_drawer_keyframes"):
        check_trained_with(checkpoint, training_recipe(config_file, Path("data/open_drawer_keyframes"),
                                                       ["aug_color_prob=0.25"]))
    saved = json.loads((model / "config.json").read_text())
    del saved["aug_color_prob"]  # a checkpoint of the code before colour augmentation existed
    (model / "config.json").write_text(json.dumps(saved))
    with pytest.raises(RuntimeError, match=r"\{'aug_color_prob': '<missing>'\}"):
        check_trained_with(checkpoint, recipe)
    # a field missing at the value its default gives is what loading the checkpoint gives it: reusable
    recipe = training_recipe(config_file, data, ["aug_color_prob=.25", "translation_window_cm=6"])
    saved["aug_color_prob"] = 0.25
    del saved["translation_window_cm"]
    (model / "config.json").write_text(json.dumps(saved))
    check_trained_with(checkpoint, recipe)
    # a field whose default changed since: a checkpoint without it ran the old default (common.OLD_DEFAULTS)
    import draccus

    recipe = training_recipe(config_file, data, [])
    saved = {**json.loads(json.dumps(draccus.encode(recipe.policy))), "type": "peract3d"}
    for k in ("aug_color_mode", "aug_color_cell_min_m"):
        del saved[k]
    saved["aug_color_cell_m"] = 0.1
    (model / "config.json").write_text(json.dumps(saved))
    with pytest.raises(RuntimeError, match=r"trained with \{'aug_color_cell_m': 0.1, 'aug_color_cell_min_m': '<missing>', "
                                           r"'aug_color_mode': '<missing>'\}, not this run's \{'aug_color_cell_m': 0.4, "
                                           r"'aug_color_cell_min_m': 0.05, 'aug_color_mode': 'recolor'\}"):
        check_trained_with(checkpoint, recipe)
    with pytest.raises(SystemExit):
        training_recipe(config_file, data, ["no_such_field=1"])
    assert "--policy.no_such_field=1" in capsys.readouterr().err


def test_env_config_rejects_unknown_condition():
    from lerobot_peract3d.sim.drawer.env_config import RobosuiteDrawerEnv

    with pytest.raises(ValueError, match="--env.task='blue'"):
        RobosuiteDrawerEnv(task="blue")


def test_two_process_training_on_cpu(recorded_dataset, tmp_path):
    """DDP on the CPU through accelerate (gloo): two ranks, no unused-parameter errors, a checkpoint.

    accelerate's `--cpu` flag runs a single process; `--multi_gpu` on a machine without GPUs starts torchrun
    ranks that accelerate puts on the CPU.
    """
    # PYTHONFAULTHANDLER: a rank sent SIGABRT prints its threads' stacks, so a hung run says where it waits
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1", "PYTHONFAULTHANDLER": "1"}
    out = tmp_path / "ddp"
    log_path = tmp_path / "ddp.log"

    def launch() -> subprocess.Popen:
        with socket.socket() as sock:  # a free rendezvous port, not the default 29500 another run may hold
            sock.bind(("127.0.0.1", 0))
            port = sock.getsockname()[1]
        cmd = [str(BIN / "accelerate"), "launch", "--multi_gpu", "--num_processes", "2", "--num_machines", "1",
               "--main_process_port", str(port),
               "--mixed_precision", "no", "--dynamo_backend", "no", "-m", "lerobot.scripts.lerobot_train",
               "--policy.type=peract3d", *TINY_CLI, f"--dataset.repo_id={RECORDED_REPO}",
               f"--dataset.root={recorded_dataset}", "--dataset.depth_output_unit=m", "--policy.device=cpu",
               "--policy.push_to_hub=false", "--wandb.enable=false", "--steps=3", "--batch_size=2",
               "--num_workers=0", "--log_freq=1", "--save_freq=3", f"--output_dir={out}"]
        with open(log_path, "w") as log_file:  # a file, not a pipe: nothing left behind can hold it open
            return subprocess.Popen(cmd, env=env, stdout=log_file, stderr=subprocess.STDOUT)

    # ~30 s alone. Beside the rest of the suite on 2 cores the ranks have once finished training and then not exited
    # (after LeRobot's "End of training"): their stacks into the log, the launcher and the ranks killed, one more
    # launch, then fail with what they printed.
    for attempt in (1, 2):
        proc = launch()
        try:
            proc.wait(timeout=240)
            break
        except subprocess.TimeoutExpired:
            kill_tree(proc.pid, dump_python_stacks=True)
            if attempt == 2:
                printed = "".join(line for line in log_path.open(errors="replace")  # the ranks' stacks, not their
                                  if not line.startswith("Extension modules"))  # lists of loaded modules
                pytest.fail(f"two-rank training did not finish in 240 s, twice; its output ends:\n{printed[-8000:]}")
            shutil.rmtree(out, ignore_errors=True)
    log = log_path.read_text(errors="replace")
    assert proc.returncode == 0, log[-4000:]
    assert "Effective batch size: 2 x 2 = 4" in log
    assert (out / "checkpoints" / "000003" / "pretrained_model" / "model.safetensors").is_file()


def test_decoding_fields_are_typed_and_checked_by_the_config():
    from benchmarks.common import INFERENCE_FIELDS, config_fields
    from lerobot_peract3d.configuration_peract3d import PerAct3DConfig

    def with_inference_fields(config, assignments):
        return config_fields(config, assignments, "--policy-field", INFERENCE_FIELDS)

    config = PerAct3DConfig()
    assert with_inference_fields(config, ["translation_window_cm=0", "inference_shifts=1"]) == {
        "translation_window_cm": 0.0, "inference_shifts": 1}
    for bad, message in [("voxel_size=50", "KEY one of"), ("translation_window_cm", "KEY one of"),
                         ("translation_window_cm=99", "translation_window_cm must be in"),
                         ("inference_shifts=2", "inference_shifts must be one of"),
                         ("inference_patches=two", "of type int")]:
        with pytest.raises(ValueError, match=message):
            with_inference_fields(config, [bad])
    assert config == PerAct3DConfig()  # the fields are returned, the config is left as it was


@pytest.mark.slow
def test_keyframe_errors_name_the_first_failing_step():
    import numpy as np
    from scipy.spatial.transform import Rotation

    from benchmarks.keyframe_errors import first_failure, step_errors
    from lerobot_peract3d.gripper_symmetry import HALF_TURN

    grasp = Rotation.from_euler("xyz", [180, -60, 10], degrees=True)
    expert = np.r_[0.1, 0.0, 1.0, grasp.as_quat(), 1.0, 0.0]
    mirrored = expert.copy()
    mirrored[3:7] = (grasp * HALF_TURN).as_quat()  # the same grasp for a parallel gripper
    mirrored[0] += 0.01
    e = step_errors(mirrored, expert)
    assert abs(e["position_cm"] - 1.0) < 1e-6 and e["rotation_deg"] < 1e-4 and e["gripper_ok"]
    off = expert.copy()
    off[1] += 0.05
    off[2] -= 0.03
    off[7] = 0.0
    steps = [e, step_errors(off, expert)]
    assert abs(steps[1]["height_cm"] + 3.0) < 1e-6 and abs(e["height_cm"]) < 1e-9  # signed: below the expert's
    assert first_failure(steps, ["pregrasp", "grasp"]) == "step 1 (grasp): position+gripper"
    assert first_failure(steps[:1], ["pregrasp"]) is None


def test_closed_fingers_diagnostic_rewrites_only_a_closed_grippers_fingers():
    import numpy as np

    from benchmarks.keyframe_errors import with_closed_fingers_at

    sl = schema.STATE_SLICES
    state = np.arange(schema.STATE_DIM, dtype=np.float32) / 100
    state[sl["fingers"]] = (0.015, -0.015)  # closed on the square bar
    closed, opened = state.copy(), state.copy()
    closed[sl["gripper_open"]], opened[sl["gripper_open"]] = 0.0, 1.0
    out = with_closed_fingers_at({"agent_pos": closed, "pixels": "kept"}, 0.0094)["agent_pos"]
    np.testing.assert_allclose(out[sl["fingers"]], (0.0094, -0.0094))
    keep = np.ones(schema.STATE_DIM, bool)
    keep[sl["fingers"]] = False
    np.testing.assert_array_equal(out[keep], closed[keep])
    np.testing.assert_allclose(closed[sl["fingers"]], (0.015, -0.015))  # the env's array is not modified
    assert with_closed_fingers_at({"agent_pos": opened}, 0.0094)["agent_pos"] is opened
    assert with_closed_fingers_at({"agent_pos": closed}, None)["agent_pos"] is closed


def test_keyframe_margin_moves_one_keyframe_along_or_across_its_way():
    import numpy as np

    from benchmarks.keyframe_margin import moved, substituted

    actions = np.zeros((3, schema.ACTION_DIM))
    actions[:, 6] = 1.0
    actions[1, :3] = (0.0, 0.2, 0.0)
    actions[2, :3] = (0.0, 0.2, 0.2)
    out = moved(actions, 2, 0.03)
    np.testing.assert_allclose(out[2, :3], (0.0, 0.2, 0.17))  # 3 cm short, back toward keyframe 1
    np.testing.assert_array_equal(np.delete(out, 2, axis=0), np.delete(actions, 2, axis=0))
    np.testing.assert_array_equal(out[2, 3:], actions[2, 3:])
    np.testing.assert_allclose(moved(actions, 1, 0.05, "next")[1, :3], (0.0, 0.2, 0.05))  # out toward keyframe 2
    with pytest.raises(ValueError, match="keyframe 0 has no previous keyframe"):
        moved(actions, 0, 0.01)
    with pytest.raises(ValueError, match="keyframe 2 has no next keyframe"):
        moved(actions, 2, 0.01, "next")
    # sideways: level, square to the way in from keyframe 0 (+y), to its left seen from above (-x)
    np.testing.assert_allclose(moved(actions, 1, 0.02, "sideways")[1, :3], (-0.02, 0.2, 0.0), atol=1e-12)
    np.testing.assert_allclose(moved(actions, 1, -0.02, "sideways")[1, :3], (0.02, 0.2, 0.0), atol=1e-12)
    with pytest.raises(ValueError, match="straight above or below it: no way between them to move sideways"):
        moved(actions, 2, 0.01, "sideways")  # keyframe 2 is straight above keyframe 1
    with pytest.raises(ValueError, match="toward must be one of"):
        moved(actions, 1, 0.01, "up")
    np.testing.assert_array_equal(substituted(actions, 1, np.arange(9.0))[1], np.arange(9.0))
    actions[2, :3] = actions[1, :3]
    with pytest.raises(ValueError, match="keyframe 2 is where keyframe 1 is"):
        moved(actions, 2, 0.01)
