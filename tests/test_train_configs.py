"""The Table I training configs (configs/*.json) through LeRobot's own parser, and `lerobot-train` resuming a run.

The config test is cheap (draccus parsing and TrainPipelineConfig.validate, no training). The resume test runs
the real `lerobot-train` CLI three times with a tiny policy on the session's recorded dataset (~30 s): a
straight 4-step run and a 2-step run resumed to 4 steps must end with identical weights and optimizer state.
That test switches off the policy's randomness (augmentation, masking, dropout): LeRobot restores the RNG state
and then builds the DataLoader iterator, which draws a seed from torch's global RNG, so a resumed run's random
stream is shifted by one draw (measured: resumed weights differ from the straight run's when augmenting).
"""

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import draccus
import pytest
from safetensors.torch import load_file

from lerobot.configs.train import TrainPipelineConfig

import lerobot_peract3d.configuration_peract3d  # noqa: F401  (registers the "peract3d" policy type)
from lerobot_peract3d.configuration_peract3d import PerAct3DConfig

from benchmarks.common import ROW_CONFIGS
from tiny_configs import RECORDED_REPO, TINY_POLICY  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
CONFIGS = {Path(config).stem: mode for mode, config in ROW_CONFIGS.items()}  # the Table I rows' config files
LEROBOT_TRAIN = Path(sys.executable).with_name("lerobot-train")


def parse(path: Path, args=()) -> TrainPipelineConfig:
    with draccus.config_type("json"):
        return draccus.parse(TrainPipelineConfig, str(path), args=list(args))


def test_table1_configs_parse_and_state_only_their_row():
    assert sorted(p.stem for p in (REPO / "configs").glob("*.json")) == sorted([*CONFIGS, "rlbench_open_drawer",
                                                                               "libero_goal", "pretrain_drawer",
                                                                               "pretrain_libero"])
    cfgs = {name: parse(REPO / "configs" / f"{name}.json") for name in CONFIGS}
    for name, cfg in cfgs.items():
        assert isinstance(cfg.policy, PerAct3DConfig)
        assert cfg.policy.reconstruction == CONFIGS[name]
        assert cfg.dataset.repo_id == "local/open_drawer" and cfg.dataset.root == "data/open_drawer_cycle_keyframes"
        assert cfg.dataset.depth_output_unit == "m"
        assert cfg.policy.push_to_hub is False and cfg.wandb.enable is False
        assert cfg.num_workers in (0, 1) and cfg.env_eval_freq == 0
        assert 0 < cfg.save_freq <= cfg.steps  # periodic checkpoints, so a run can be resumed
        cfg.validate()  # what lerobot-train runs after parsing (presets, output dir, hub checks)
        assert cfg.optimizer.lr == cfg.policy.optimizer_lr
        # a config says its row and nothing else of the policy: the rest is PerAct3DConfig's defaults
        stated = json.loads((REPO / "configs" / f"{name}.json").read_text())["policy"]
        assert set(stated) == {"type", "reconstruction"}, name
        assert cfg.steps == cfg.policy.scheduler_decay_steps  # the default schedule spans the recipe's run
    runs = {name: {k: getattr(cfg, k) for k in ("seed", "batch_size", "steps", "num_workers", "log_freq", "save_freq")}
            for name, cfg in cfgs.items()}
    assert len({json.dumps(r, sort_keys=True) for r in runs.values()}) == 1 and runs["peract_baseline"]["batch_size"] == 8


def test_pretraining_config_is_the_masked_recipe_with_the_pretrain_objective():
    """configs/pretrain_drawer.json differs from the masked row's file in its objective, data and output only."""
    pre, masked = parse(REPO / "configs" / "pretrain_drawer.json"), parse(REPO / "configs" / "masked_reconstruction.json")
    pre.validate()
    assert pre.policy.objective == "pretrain" and masked.policy.objective == "policy"
    assert dataclasses.replace(pre.policy, objective="policy") == masked.policy
    for k in ("seed", "batch_size", "steps", "num_workers", "save_freq"):
        assert getattr(pre, k) == getattr(masked, k), k
    assert pre.dataset.depth_output_unit == "m" and pre.dataset.root != masked.dataset.root


def test_libero_pretraining_config_is_the_libero_recipe_with_the_pretrain_objective():
    """configs/pretrain_libero.json differs from configs/libero_goal.json in its objective, data, run length and
    output only, so a fine-tune from it (which takes the checkpoint's policy config) trains the LIBERO recipe."""
    pre, goal = parse(REPO / "configs" / "pretrain_libero.json"), parse(REPO / "configs" / "libero_goal.json")
    pre.validate()
    assert pre.policy.objective == "pretrain" and goal.policy.objective == "policy"
    assert pre.policy.scheduler_decay_steps == pre.steps
    assert dataclasses.replace(pre.policy, objective="policy", scheduler_decay_steps=goal.steps) == goal.policy
    for k in ("seed", "batch_size", "num_workers"):
        assert getattr(pre, k) == getattr(goal, k), k
    assert pre.dataset.depth_output_unit == "m" and pre.dataset.root != goal.dataset.root


def test_defaults_are_the_masked_row_of_table1():
    """`lerobot-train --policy.type=peract3d` trains the policy of Table I's masked row: the default config is,
    field for field, what the masked row's file gives."""
    masked = parse(REPO / "configs" / "masked_reconstruction.json").policy
    assert draccus.encode(PerAct3DConfig()) == draccus.encode(masked)


def test_configs_lr_schedule_spans_the_run_and_bad_fields_are_refused():
    """Our configs through LeRobot's own optimizer and scheduler factories: the lr warms up to optimizer_lr
    and decays to scheduler_decay_lr at the run's last step; a `--budget`-shortened run (table1) gets the same
    shape squeezed in. A bad field value stops the parse with its name."""
    import torch

    for name in CONFIGS:
        for steps in (None, 250):
            cfg = parse(REPO / "configs" / f"{name}.json", [f"--steps={steps}"] if steps else [])
            cfg.validate()  # lerobot-train's step that fills the optimizer and scheduler from the policy's presets
            p = cfg.policy
            param = torch.nn.Parameter(torch.zeros(1))
            opt = cfg.optimizer.build([param])
            sched = cfg.scheduler.build(opt, cfg.steps)
            lrs = []
            for _ in range(cfg.steps):
                lrs.append(opt.param_groups[0]["lr"])
                opt.step()
                sched.step()
            assert lrs[0] < 0.1 * p.optimizer_lr, name  # warm-up starts at peak / (warm-up steps + 1)
            assert max(lrs) == pytest.approx(p.optimizer_lr, rel=0.02), name
            assert lrs[-1] == pytest.approx(p.scheduler_decay_lr, rel=0.05), (name, steps)  # decayed at the end
    for bad, field in (("--policy.mask_scope=everything", "mask_scope"),
                       ("--policy.aug_color_prob=1.5", "aug_color_prob"),
                       ("--policy.aug_finger_m=0.05", "aug_finger_m"),
                       ("--policy.translation_window_cm=20", "translation_window_cm")):
        with pytest.raises(Exception) as info:
            parse(REPO / "configs" / "masked_reconstruction.json", [bad])
        chain, e = [], info.value  # draccus wraps our ValueError; the root of the chain names the field
        while e is not None:
            chain.append(e)
            e = e.__cause__ or e.__context__
        assert isinstance(chain[-1], ValueError) and field in str(chain[-1]), chain


def test_preset_optimizer_is_fused_adamw_with_the_same_updates():
    """lerobot-train builds the policy's preset: AdamW on torch's fused kernel. Its steps must match torch's
    reference AdamW (LeRobot's default there) on the same gradients, weight decay included."""
    import torch

    cfg = parse(REPO / "configs" / "masked_reconstruction.json", [])
    cfg.validate()
    assert type(cfg.optimizer).__name__ == "FusedAdamWConfig" and cfg.optimizer.fused
    torch.manual_seed(0)
    start = [torch.randn(37, 5), torch.randn(11)]
    grads = [[torch.randn_like(t) for t in start] for _ in range(5)]
    finals = []
    for build in (cfg.optimizer.build, lambda ps: torch.optim.AdamW(ps, lr=cfg.optimizer.lr, betas=cfg.optimizer.betas,
                                                                    weight_decay=cfg.optimizer.weight_decay)):
        params = [torch.nn.Parameter(t.clone()) for t in start]
        opt = build(params)
        for step in grads:
            for p, g in zip(params, step):
                p.grad = g.clone()
            opt.step()
        finals.append([p.detach() for p in params])
    assert opt.defaults.get("fused") is not True  # the reference really is the unfused loop
    for got, want, first in zip(finals[0], finals[1], start):
        assert not torch.equal(got, first)
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)


def _train(*args: str) -> None:
    env = dict(os.environ, HF_HUB_OFFLINE="1", OMP_NUM_THREADS="1", MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    res = subprocess.run([str(LEROBOT_TRAIN), *args], cwd=REPO, env=env, capture_output=True, text=True,
                         timeout=240)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]


def test_resume_continues_a_run_exactly(recorded_dataset, tmp_path):
    tiny = [f"--policy.{k}={v}" for k, v in TINY_POLICY.items()]
    deterministic = ["--policy.augment=false", "--policy.input_dropout=0", "--policy.attn_dropout=0"]
    common = ["--config_path=configs/full_reconstruction.json", f"--dataset.root={recorded_dataset}",
              f"--dataset.repo_id={RECORDED_REPO}", "--batch_size=2", "--log_freq=1", *tiny,
              *deterministic]
    straight, split = tmp_path / "straight", tmp_path / "split"
    _train(*common, "--steps=4", "--save_freq=4", f"--output_dir={straight}")
    # a run of the same length interrupted after its step-2 checkpoint (the lr schedule spans the whole run)
    _train(*common, "--steps=4", "--save_freq=2", f"--output_dir={split}")
    shutil.rmtree(split / "checkpoints" / "000004")
    (split / "checkpoints" / "last").unlink()
    (split / "checkpoints" / "last").symlink_to("000002")
    last = split / "checkpoints" / "last" / "pretrained_model"
    _train("--resume=true", f"--config_path={last / 'train_config.json'}")

    a, b = straight / "checkpoints" / "000004", split / "checkpoints" / "000004"
    assert json.loads((b / "training_state" / "training_step.json").read_text())["step"] == 4
    wa, wb = load_file(a / "pretrained_model" / "model.safetensors"), load_file(b / "pretrained_model" / "model.safetensors")
    w2 = load_file(split / "checkpoints" / "000002" / "pretrained_model" / "model.safetensors")
    assert wa.keys() == wb.keys()
    assert any(not w2[k].equal(wb[k]) for k in wb)  # the resumed run did train
    for k in wa:
        assert wa[k].equal(wb[k]), k
    oa = load_file(a / "training_state" / "optimizer_state.safetensors")
    ob = load_file(b / "training_state" / "optimizer_state.safetensors")
    for k in oa:
        assert oa[k].equal(ob[k]), k


def test_libero_config_is_the_masked_recipe_over_its_own_run_and_the_benchmark_reads_it():
    """configs/libero_goal.json: the masked row with the cosine decay spanning its run, on the LIBERO dataset that
    benchmarks.libero records (its demos a task named in the folder), checkpoints the rule compares."""
    from benchmarks import libero
    from benchmarks.common import OLD_DEFAULTS

    cfg = parse(REPO / "configs" / "libero_goal.json")
    cfg.validate()
    default = draccus.encode(PerAct3DConfig())
    changed = {k: v for k, v in draccus.encode(cfg.policy).items() if v != default[k]}
    # the colour augmentation it was measured with (the drawer recipe's recolouring was chosen in our world only)
    assert changed == {"scheduler_decay_steps": cfg.steps, **OLD_DEFAULTS}
    assert cfg.steps % cfg.save_freq == 0 and cfg.policy.reconstruction == "masked"
    args = libero.parse_args([])
    assert (args.steps, args.data) == (cfg.steps, Path(cfg.dataset.root)) and args.demos in (10, 25)
