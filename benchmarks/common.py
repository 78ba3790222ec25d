"""What the benchmarks share: the Table I rows, running a CLI step, the lerobot-train command, a lerobot-eval cell
and its Wilson interval, the seed ranges and the recorded demo sets, and the checks that a reused training is the
one a table says it is.

Seeds: training demos 0-9 (`TRAIN_SEED`), validation demos from 1000 (`VALIDATION_SEED`: two sets of 20, the
closed-loop validation episodes replay their poses), evaluation episodes from schema.EVAL_SEED_OFFSET (100000).
Designs are chosen on the validation seeds; evaluation seeds only report.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
from scipy.stats import binomtest

from lerobot_peract3d.cards import PAPER_TABLE_I
from lerobot_peract3d.schema import DRAWERS

BIN = Path(sys.executable).parent  # lerobot-train, lerobot-eval of this environment
# Table I's rows: name -> (the config file that trains it, its reconstruction mode), in the paper's order
ROW_CONFIGS = {"none": "configs/peract_baseline.json", "full": "configs/full_reconstruction.json",
               "masked": "configs/masked_reconstruction.json"}
ROWS = {PAPER_TABLE_I[mode][0]: (config, mode) for mode, config in ROW_CONFIGS.items()}
ROW_NAMES = {mode: name for name, (_, mode) in ROWS.items()}  # reconstruction mode -> row name
REPO_ID = "local/open_drawer"
TRAIN_SEED = 0
DEMO_AUGMENTATION_EVERY = 10  # PerAct's demo augmentation: every 10th frame besides the keyframes
TRAIN_DATA = Path("data/open_drawer_keyframes")  # 10 demos with random drawers, as the paper drew them
VALIDATION_DATA = Path("data/validation_keyframes")
VALIDATION_SEED = 1000
VALIDATION_DEMOS = 20
SUMMARY_EFFECT_POINTS = 5.0  # the difference whose seed count the paired reports give
BOOTSTRAP_DRAWS = 10_000
SECOND_VALIDATION_DATA = Path("data/validation2_keyframes")  # 20 more, for choices made on the first set
SECOND_VALIDATION_SEED = VALIDATION_SEED + VALIDATION_DEMOS


def record_once(root: Path, cmd: list[str], log: Path | None = None, threads: int | None = None) -> bool:
    """Run a recording or import command (`cmd`, its `--root` added here) unless `root` holds a dataset; whether it
    ran. It writes into `<root>.recording` beside root, renamed to root only once the command has finished, so a
    recording cut off part-way is never taken for the finished dataset: the next call starts it again."""
    if (root / "meta" / "info.json").is_file():
        return False
    from conversion.write_path import staging_dir

    partial = root.with_name(root.name + ".recording")
    leftovers = (partial, staging_dir(partial), partial.absolute().parent / f".{partial.name}.lock")
    for leftover in leftovers:
        if leftover.is_dir():
            shutil.rmtree(leftover)
        elif leftover.exists():
            leftover.unlink()
    cmd = [*cmd, "--root", str(partial)]
    if log is None:
        print("$ " + " ".join(cmd), flush=True)
        subprocess.run(cmd, check=True)
    else:
        run(cmd, log, threads=threads)
    if not (partial / "meta" / "info.json").is_file():
        raise RuntimeError(f"{' '.join(cmd)} finished without writing a dataset at {partial}")
    partial.rename(root)
    leftovers[-1].unlink(missing_ok=True)  # the writer's lock file, of a folder that no longer exists
    return True


def record_demos(root: Path, repo_id: str, seed: int, episodes: int, drawer: str = "random",
                 frames: str = "keyframes", log: Path | None = None) -> None:
    """`conversion.record` of `episodes` open_drawer demos from `seed`, with PerAct's replay frames, unless the
    dataset is there."""
    record_once(root, [sys.executable, "-m", "conversion.record", "--repo-id", repo_id, "--episodes", str(episodes),
                       "--condition", "open_drawer", "--drawer", drawer, "--seed", str(seed), "--frames", frames,
                       "--every", str(DEMO_AUGMENTATION_EVERY)], log)


def train_command(config: str | Path, data: Path, output_dir: Path, steps: int, *, repo_id: str = REPO_ID,
                  save_freq: int | None = None, seed: int | None = None, policy_args=(), extra=()) -> list[str]:
    """The stock `lerobot-train` of a config on a dataset: `steps` steps, a checkpoint every `save_freq` (default:
    at the end), `policy_args` ("KEY=VALUE") as `--policy.KEY=VALUE`, `extra` flags as they are."""
    cmd = [str(BIN / "lerobot-train"), f"--config_path={config}", f"--dataset.root={data}",
           f"--dataset.repo_id={repo_id}", f"--steps={steps}", f"--save_freq={save_freq or steps}",
           f"--output_dir={output_dir}"]
    if seed is not None:
        cmd.append(f"--seed={seed}")
    return cmd + list(extra) + [f"--policy.{a}" for a in policy_args]


def verdict(ci95) -> str:
    """What a rule reads from a paired difference's 95% interval (points)."""
    low, high = ci95
    return "helps" if low > 0 else "hurts" if high < 0 else "no difference we can detect"


def paired_difference(row: np.ndarray, baseline: np.ndarray, rng: np.random.Generator) -> dict:
    """Mean difference in success points (row - baseline) over seeds x paired episodes, its 95% bootstrap interval
    (seeds resampled, then episodes within each resampled seed), and the seeds a 5-point difference would need."""
    diff = 100 * (row - baseline)  # (S, E) in points
    s, e = diff.shape
    seed_draw = rng.integers(0, s, size=(BOOTSTRAP_DRAWS, s))
    episode_draw = rng.integers(0, e, size=(BOOTSTRAP_DRAWS, s, e))
    boot = diff[seed_draw[..., None], episode_draw].mean(axis=(1, 2))
    per_seed = diff.mean(1)
    sd = float(per_seed.std(ddof=1)) if s > 1 else float("nan")
    z = 1.959964 + 0.841621  # two-sided 5%, 80% power
    needed = math.ceil((z * sd / SUMMARY_EFFECT_POINTS) ** 2) if s > 1 and sd > 0 else None
    return {"mean_points": float(diff.mean()), "ci95": [float(np.percentile(boot, 2.5)), float(np.percentile(boot, 97.5))],
            "per_seed_points": [float(x) for x in per_seed], "per_seed_sd_points": sd,
            f"seeds_for_{SUMMARY_EFFECT_POINTS:g}_points": needed}


def wilson(successes: int, n: int) -> tuple[float, float]:
    """Wilson score 95% interval for a binomial proportion, in percent (scipy's)."""
    if n == 0:
        return 0.0, 100.0
    ci = binomtest(successes, n).proportion_ci(confidence_level=0.95, method="wilson")
    return 100 * float(ci.low), 100 * float(ci.high)


def run(cmd: list[str], log: Path, threads: int | None = None, slots: threading.Semaphore | None = None) -> None:
    """Run one CLI step, its output in `log`; fail loudly with the log's tail. With `slots`, the step waits for
    one (a core), so that steps started from several threads never run more processes than there are slots."""
    log.parent.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    if threads is not None:
        env["OMP_NUM_THREADS"] = str(threads)
    with slots or contextlib.nullcontext(), open(log, "w") as f:
        print(f"$ {' '.join(cmd)}", flush=True)
        rc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=env).returncode
    if rc:
        raise RuntimeError(f"{cmd[0]} failed (exit {rc}); last lines of {log}:\n" + "".join(open(log).readlines()[-30:]))


def eval_command(checkpoint: Path, env_args: list[str], episodes: int, out: Path) -> list[str]:
    """lerobot-eval of one checkpoint on the CPU, one env at a time, into `out`; `env_args` pick the env."""
    return [str(BIN / "lerobot-eval"), f"--policy.path={checkpoint}", *env_args, f"--eval.n_episodes={episodes}",
            "--eval.batch_size=1", "--policy.device=cpu", f"--output_dir={out}"]


def evaluate(checkpoint: Path, condition: str, episodes: int, out: Path, seed: int, seed_offset: int | None = None,
             threads: int | None = None, policy_args: tuple[str, ...] = (),
             slots: threading.Semaphore | None = None) -> list[bool]:
    """Per-episode successes of one lerobot-eval run (reused if it already ran with the same policy_args);
    policy_args ("KEY=VALUE") override the checkpoint's policy config, as `--policy.KEY=VALUE`."""
    info = out / "eval_info.json"
    args_file = out / "policy_args.json"
    if info.is_file():
        ran_with = json.loads(args_file.read_text()) if args_file.is_file() else []
        if ran_with != list(policy_args):
            raise RuntimeError(f"{out} holds a run with policy args {ran_with}, not {list(policy_args)}: "
                               "remove it or pass another output folder")
    else:
        cmd = eval_command(checkpoint, ["--env.type=robosuite_drawer", f"--env.task={condition}"], episodes, out)
        cmd.append(f"--seed={seed}")
        if seed_offset is not None:
            cmd.append(f"--env.seed_offset={seed_offset}")
        cmd += [f"--policy.{a}" for a in policy_args]
        run(cmd, out.with_suffix(".log"), threads, slots)
        args_file.write_text(json.dumps(list(policy_args)))
    return eval_successes(out)


def eval_successes(out: Path) -> list[bool]:
    """Per-episode successes of the lerobot-eval run written to `out`."""
    metrics = json.loads((out / "eval_info.json").read_text())["per_task"][0]["metrics"]
    return [bool(s) for s in metrics["successes"]]


def per_drawer(successes: dict[str, list[bool]], first_seed: int) -> dict[str, dict]:
    """Successes per target drawer, pooled over the conditions; episode i of a condition has seed
    first_seed + i, and that seed draws its drawer. Table I's failures gather on one drawer, which a condition's
    own 25 episodes (4 to 12 of each drawer on the eval seeds) show too faintly."""
    from lerobot_peract3d.sim.drawer.world import draw_episode

    pooled: dict[str, list[bool]] = {}
    for condition, ok in successes.items():
        for i, s in enumerate(ok):
            pooled.setdefault(draw_episode(first_seed + i, condition).drawer, []).append(bool(s))
    return {d: {"successes": sum(pooled[d]), "episodes": len(pooled[d])} for d in DRAWERS if d in pooled}


def drawer_table(results: dict) -> str:
    """Markdown: one row per results entry, successes per target drawer (its "per_drawer")."""
    lines = ["| model | " + " | ".join(DRAWERS) + " |", "|" + "---|" * (len(DRAWERS) + 1)]
    for row, r in results.items():
        cells = [f"{v['successes']}/{v['episodes']}" if (v := r["per_drawer"].get(d)) else "-" for d in DRAWERS]
        lines.append(f"| {row} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


FILLED_AT_TRAINING = ("input_features", "output_features")  # policy fields lerobot-train sets from the dataset
FILLED_FROM_DATASET = ("cameras", "scene_bounds", "depth_unit", "instructions")  # None in a recipe: the policy reads the dataset's
# Fields whose default changed: what a training (or a report) saved without the field ran with. The colour
# transform and cell edge of the code before "recolor" was adopted.
OLD_DEFAULTS = {"aug_color_mode": "gain_shift", "aug_color_cell_min_m": 0.0, "aug_color_cell_m": 0.1}


def training_recipe(config_path: str, data: Path, train_args: list[str]):
    """The TrainPipelineConfig lerobot-train builds from a row's file, `--data` and `--train-arg`, parsed by the same
    draccus parser, so a bad KEY=VALUE is refused before anything runs."""
    import draccus
    from lerobot.configs.train import TrainPipelineConfig

    import lerobot_peract3d.configuration_peract3d  # noqa: F401  (registers the "peract3d" policy type)

    with draccus.config_type("json"):
        return draccus.parse(TrainPipelineConfig, config_path,
                             args=[f"--dataset.root={data}"] + [f"--policy.{a}" for a in train_args])


def recipe_fields(recipe) -> dict:
    """The policy fields a training recipe fixes (JSON values): those the dataset fills are left out."""
    import draccus

    return {k: v for k, v in draccus.encode(recipe.policy).items()
            if k not in FILLED_AT_TRAINING and not (k in FILLED_FROM_DATASET and v is None)}


def recipe_differences(saved: dict, recipe) -> dict:
    """The fields of `recipe` that a training saved with the policy fields `saved` ran otherwise, as saved. A field
    `saved` lacks (code older than the field) counts as what that code ran: OLD_DEFAULTS' value, else today's
    default."""
    import draccus

    defaults = {**draccus.encode(type(recipe.policy)()), **OLD_DEFAULTS}
    return {k: saved.get(k, "<missing>") for k, v in recipe_fields(recipe).items()
            if saved.get(k, defaults.get(k, "<missing>")) != v}


def check_trained_with(checkpoint: Path, recipe) -> None:
    """A reused training must have been run with the row's recipe (every policy field, and the demos), or the row
    is not what the table says: a run of an older recipe is refused (`recipe_differences`). Scene bounds, cameras
    and depth unit left None in the recipe are the dataset's, which the saved config holds."""
    model = checkpoint / "pretrained_model"
    other = recipe_differences(json.loads((model / "config.json").read_text()), recipe)
    if other:
        expected = recipe_fields(recipe)
        raise RuntimeError(f"{model / 'config.json'} was trained with {other}, not this run's "
                           f"{ {k: expected[k] for k in other} }: remove its run or pass another --out")
    trained_on = json.loads((model / "train_config.json").read_text())["dataset"]["root"]
    if Path(trained_on) != Path(recipe.dataset.root):
        raise RuntimeError(f"{model / 'train_config.json'} was trained on {trained_on}, not --data "
                           f"{recipe.dataset.root}: remove its run or pass another --out")


def check_demo_drawers(data: Path, drawer: str) -> None:
    """The recorded demos' drawers must be the ones `--drawer` gives their seeds: a dataset recorded another way
    would train every row on other demos than the command says."""
    from conversion.dataset_format import recorded_drawers
    from lerobot_peract3d.sim.drawer.world import draw_episode

    other = {s: d for s, d in recorded_drawers(data).items() if d != draw_episode(s, drawer=drawer).drawer}
    if other:
        raise RuntimeError(f"{data} holds demos whose drawers are not --drawer {drawer}'s (seed: drawer {other}): "
                           "remove it, or pass the --drawer it was recorded with")


def keyframe_rows(ds) -> list[tuple[int, int]]:
    """(dataset index, keyframe step) of every row evaluation would observe: an episode's first frame and its
    keyframes except the last (whose next keyframe is itself)."""
    cols = ds.hf_dataset.select_columns(["episode_index", "frame_index", "keyframe.is_keyframe",
                                         "keyframe.next_index"]).with_format("numpy")[:]
    ep = np.asarray(cols["episode_index"]).ravel()
    frame = np.asarray(cols["frame_index"]).ravel()
    is_kf = np.asarray(cols["keyframe.is_keyframe"]).ravel()
    nxt = np.asarray(cols["keyframe.next_index"]).ravel()
    out, step = [], {}
    for i in range(len(ep)):
        row_in_episode = i - int(np.argmax(ep == ep[i]))
        if (frame[i] == 0 or is_kf[i]) and nxt[i] != row_in_episode:
            step[ep[i]] = step.get(ep[i], -1) + 1
            out.append((i, step[ep[i]]))
    return out


INFERENCE_FIELDS = ("inference_shifts", "translation_window_cm", "inference_patches")  # read at select_action


def config_fields(config, assignments, flag: str, allowed, refused: dict[str, str] | None = None) -> dict:
    """`KEY=VALUE` fields of a policy config, typed as `config`'s values and checked by the config's own validation
    (ranges, choices), so a bad one stops a run before anything trains or evaluates. `refused`: why a known key is
    not `allowed` here (a decoding field, a field the rows set)."""
    refused = refused or {}
    fields = {}
    for assignment in assignments:
        key, sep, value = assignment.partition("=")
        if not sep or key not in allowed:
            raise ValueError(f"{flag} {assignment!r}: " + (refused.get(key) if sep and key in refused else
                                                           f"give KEY=VALUE with KEY one of {tuple(allowed)}"))
        kind = type(getattr(config, key))
        if kind is bool:
            if value.lower() not in ("true", "false"):
                raise ValueError(f"{flag} {assignment!r}: {key} is true or false")
            typed = value.lower() == "true"
        else:
            try:
                typed = kind(value)
            except ValueError:
                raise ValueError(f"{flag} {assignment!r}: {key} must be of type {kind.__name__}") from None
        try:
            dataclasses.replace(config, **{key: typed})
        except ValueError as err:
            raise ValueError(f"{flag} {assignment!r}: {err}") from None
        fields[key] = typed
    return fields


def load_rows(ds, indices: list[int]) -> list[dict]:
    return [ds[i] for i in indices]


def load_policy(checkpoint: Path, policy_args: tuple[str, ...] = ()):
    """A saved policy with `policy_args` ("KEY=VALUE") overriding its config, parsed as lerobot-eval parses
    `--policy.KEY=VALUE`, so an offline score and a closed-loop one can run the same setting."""
    import draccus
    from lerobot.configs.policies import PreTrainedConfig

    from lerobot_peract3d.modeling_peract3d import PerAct3DPolicy

    try:
        config = PreTrainedConfig.from_pretrained(checkpoint, cli_overrides=[f"--{a}" for a in policy_args])
    except draccus.utils.ParsingError as e:  # its message hides the config's own error
        raise ValueError(f"policy args {list(policy_args)} for {checkpoint}: {e.__cause__ or e}") from e
    return PerAct3DPolicy.from_pretrained(checkpoint, config=config)
