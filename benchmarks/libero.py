"""LIBERO-Goal in the benchmark's protocol: record, train the PerAct and masked rows, evaluate on LIBERO's fixed
initial states, and set the published figures beside them.

    python -m benchmarks.libero                                    # the whole run (resumes finished steps)
    python -m benchmarks.libero --validate --first-seed 1000 --episodes 5   # fresh placements: choosing on these
    python -m benchmarks.libero --report-only                      # the report of what finished
    python -m benchmarks.libero --tasks open_the_middle_drawer_of_the_cabinet   # one task's cells: a partial report

1. records `--demos` expert demos a task of all ten tasks with `conversion.record --world libero` (placement seeds
   from 0, PerAct's replay: keyframes and every 10th frame), unless the dataset is there;
2. trains each row (`--rows`, PerAct = reconstruction none, masked; pretrained = masked fine-tuned from the
   `--pretrained` checkpoint) at each training seed (`--seeds`) with `configs/libero_goal.json` and stock
   `lerobot-train`, one thread each, `--jobs` steps at a time;
3. evaluates every checkpoint with `lerobot-eval --env.type=libero_rgbd --env.task=libero_goal`: every task from
   the benchmark's fixed initial states 0..49 in order (`--eval.n_episodes=50`, LIBERO's protocol: 10 settling
   steps, LIBERO's own success, 300 control steps), each episode logged (control steps, the step of its success);
   with `--validate`, on fresh placements from `--first-seed` instead (never the fixed states: the validation
   measure designs are chosen on), into another folder and report; with `--checkpoint tail_average`, each
   training's tail average (`lerobot_peract3d.checkpoint_average`) instead of its last checkpoint; with
   `--policy-field KEY=VALUE`, decoded with one of `select_action`'s fields changed (e.g. `inference_shifts=1`);
4. writes the report (`--report` .json / .md / .png): success per task and row with Wilson 95% intervals, each
   seed and their mean, the control steps used, successes after the limit (failures in the headline figure),
   training and evaluation time, and the published LIBERO-Goal figures beside them; with `--baseline`, each cell
   paired with the same row, seed and step of an earlier report (another recording of the demos, say), on the
   tasks this run evaluated; the paired differences masked - PerAct, and pretrained - masked and - PerAct where
   those rows ran. With `--tasks`, only those tasks are evaluated and reported: the report's title says how many
   of the suite's ten it holds, and its averages are over them alone.
Every step is a real CLI run; a finished one is reused (a training must hold the run's recipe and data).
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from benchmarks.common import (
    INFERENCE_FIELDS, ROW_NAMES, check_trained_with, config_fields, eval_command, paired_difference, record_once, run,
    train_command, training_recipe, wilson,
)
from lerobot_peract3d import schema

CONFIG = "configs/libero_goal.json"
SUITE = "libero_goal"
REPO_ID = "local/libero_goal"
DEMO_SEED = 0  # training placements: seeds from 0 per task
VALIDATION_SEED = 1000  # validation placements: seeds from 1000 per task, never the benchmark's fixed states
CHECKPOINTS = ("last", "tail_average")  # --checkpoint: which policy of one training is evaluated
ROW_MODES = {"PerAct": "none", "masked": "masked", "pretrained": "masked"}
# a row's name in the reports; "pretrained" is fine-tuned from --pretrained (an objective="pretrain" checkpoint)
ROW_LABELS = {"PerAct": ROW_NAMES["none"], "masked": ROW_NAMES["masked"], "pretrained": "pretrained + masked"}
# the paired differences a report gives, where both rows ran: (row, baseline)
PAIRS = (("masked", "PerAct"), ("pretrained", "masked"), ("pretrained", "PerAct"))
# Published LIBERO-Goal success (%), with their sources; all use LIBERO's 50 human demos a task, per-step actions
# and robosuite 1.4
PUBLISHED = {
    "Diffusion Policy": (68.3, "OpenVLA's fine-tuning table"),
    "Octo": (84.6, "OpenVLA's fine-tuning table"),
    "OpenVLA": (79.2, "OpenVLA's fine-tuning table"),
    "pi0-FAST": (88.6, "openpi's LIBERO example"),
    "pi0": (95.8, "openpi's LIBERO example"),
    "pi0.5": (98.0, "LeRobot's LIBERO docs"),
}


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.libero", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--demos", type=int, default=None, help="expert demos a task (default: the config's dataset's)")
    ap.add_argument("--steps", type=int, default=None, help="training steps (default: the config's)")
    ap.add_argument("--rows", nargs="+", default=["PerAct", "masked"], choices=list(ROW_MODES),
                    help="PerAct and masked train from scratch; pretrained fine-tunes --pretrained")
    ap.add_argument("--pretrained", type=Path, default=None,
                    help="with --rows pretrained: the pretrained_model folder of an objective=pretrain training")
    ap.add_argument("--seeds", nargs="+", type=int, default=[1000, 1001], help="training seeds")
    ap.add_argument("--episodes", type=int, default=50, help="episodes a task (the benchmark: 50 initial states)")
    ap.add_argument("--validate", action="store_true",
                    help="evaluate on fresh placements from --first-seed (validation), not the fixed initial states")
    ap.add_argument("--first-seed", type=int, default=VALIDATION_SEED, help="with --validate: the first placement seed")
    ap.add_argument("--checkpoint-steps", nargs="+", type=int, default=None,
                    help="with --validate: evaluate these saved steps of each training too (default: the last)")
    ap.add_argument("--checkpoint", choices=CHECKPOINTS, default="last",
                    help="which policy of a training to evaluate: its last checkpoint, or the tail average "
                         "(lerobot_peract3d.checkpoint_average of the last 40 %% of its steps; the training then "
                         "saves a checkpoint every tenth of its steps)")
    ap.add_argument("--policy-field", action="append", default=[], metavar="KEY=VALUE",
                    help="evaluate with one of select_action's decoding fields of the checkpoint changed (lerobot-eval's "
                         "--policy.KEY=VALUE), e.g. inference_shifts=1; its episodes go to their own folder")
    ap.add_argument("--train-field", action="append", default=[], metavar="KEY=VALUE",
                    help="train every row with one policy field changed (lerobot-train's --policy.KEY=VALUE), e.g. "
                         "mask_scope=reconstruction; its cells go to their own folders")
    ap.add_argument("--tasks", nargs="+", default=None,
                    help="evaluate and report only these tasks of the suite (default: all ten; fewer: a partial "
                         "report, e.g. the task whose demos changed first)")
    ap.add_argument("--jobs", type=int, default=2, help="steps at once, one thread each")
    ap.add_argument("--out", type=Path, default=Path("outputs/libero"))
    ap.add_argument("--report", type=Path, default=None,
                    help="path stem of the report (default docs/results/libero_goal, _validation with --validate)")
    ap.add_argument("--report-only", action="store_true", help="rewrite the report from what finished; run nothing")
    ap.add_argument("--baseline", type=Path, default=None,
                    help="a committed report's .json: pair each cell with its cell of the same row, seed and step")
    args = ap.parse_args(argv)
    if ("pretrained" in args.rows) != (args.pretrained is not None):
        ap.error("--rows pretrained fine-tunes --pretrained: pass both or neither")
    from lerobot_peract3d.sim.libero.env_config import suite_tasks

    tasks = suite_tasks(SUITE)
    if args.tasks is not None and (unknown := sorted(set(args.tasks) - set(tasks))):
        ap.error(f"--tasks {unknown}: not tasks of {SUITE} ({', '.join(tasks)})")
    args.tasks = [t for t in tasks if args.tasks is None or t in args.tasks]  # the suite's order
    args.all_tasks = len(args.tasks) == len(tasks)
    recipe = json.loads(Path(CONFIG).read_text())
    args.steps = args.steps or recipe["steps"]
    args.data = Path(recipe["dataset"]["root"]) if args.demos is None else Path(f"data/libero_goal_{args.demos}demos")
    args.demos = args.demos or recipe_demos(args.data)
    if args.report is None:
        args.report = Path("docs/results/libero_goal" + ("_validation" if args.validate else ""))
    if args.checkpoint == "tail_average" and (args.steps % 10 or args.checkpoint_steps):
        ap.error(f"--checkpoint tail_average saves every tenth of --steps ({args.steps}, a multiple of 10) and "
                 "evaluates their tail average only: --checkpoint-steps does not apply")
    from lerobot_peract3d.configuration_peract3d import PerAct3DConfig

    try:
        args.policy_fields = config_fields(PerAct3DConfig(), args.policy_field, "--policy-field", INFERENCE_FIELDS)
        args.train_fields = training_fields(args.train_field)
    except ValueError as err:
        ap.error(str(err))
    if args.validate and not VALIDATION_SEED <= args.first_seed < schema.EVAL_SEED_OFFSET:
        ap.error(f"--first-seed {args.first_seed}: validation placements are seeds in [{VALIDATION_SEED}, "
                 f"{schema.EVAL_SEED_OFFSET})")
    return args


SET_BY_ROWS = ("reconstruction", "objective", "scheduler_decay_steps")  # what each row and --steps set themselves


def training_fields(assignments: list[str]) -> dict:
    """`KEY=VALUE` policy fields to train every row with; decoding fields (--policy-field) and the fields the rows
    set are refused by name."""
    import dataclasses

    from lerobot_peract3d.configuration_peract3d import PerAct3DConfig

    default = PerAct3DConfig()
    refused = {f.name: "not a scalar field of PerAct3DConfig" for f in dataclasses.fields(default)
               if not isinstance(getattr(default, f.name), (bool, int, float, str))}
    refused.update({k: "a decoding field: use --policy-field" for k in INFERENCE_FIELDS})
    refused.update({k: "set by --rows and --steps" for k in SET_BY_ROWS})
    allowed = [f.name for f in dataclasses.fields(default) if f.name not in refused]
    return config_fields(default, assignments, "--train-field", allowed, refused)


def recipe_demos(data: Path) -> int:
    """The demos a task of the config's dataset, from its folder name (data/libero_goal_<N>demos)."""
    name = data.name
    if not (name.startswith("libero_goal_") and name.endswith("demos")):
        raise SystemExit(f"{CONFIG}'s dataset {data} is not named libero_goal_<N>demos: pass --demos")
    return int(name[len("libero_goal_"):-len("demos")])


def record(args: argparse.Namespace) -> float:
    """The training demos, unless recorded; returns the seconds it took (0 when reused)."""
    start = time.perf_counter()
    ran = record_once(args.data, [sys.executable, "-m", "conversion.record", "--world", "libero", "--suite", SUITE,
                                  "--task", "all", "--repo-id", REPO_ID, "--episodes", str(args.demos), "--seed",
                                  str(DEMO_SEED), "--frames", "keyframes", "--every", "10"],
                      args.out / f"record_{args.demos}demos.log", threads=1)
    return time.perf_counter() - start if ran else 0.0


def cell_folder(args: argparse.Namespace, row: str, seed: int) -> Path:
    trained_with = "".join(f"_{k}{v}" for k, v in args.train_fields.items())
    return args.out / f"{args.demos}demos_{args.steps}steps" / f"{row}{trained_with}" / f"seed{seed}"


def training_policy_args(args: argparse.Namespace, row: str) -> list[str]:
    """The row's policy fields for lerobot-train (as --policy.KEY=VALUE), then --train-field's."""
    policy_args = [f"reconstruction={ROW_MODES[row]}", f"scheduler_decay_steps={args.steps}"]
    if row == "pretrained":  # LeRobot's fine-tuning: every weight from the checkpoint, optimizer and schedule fresh
        policy_args.append("objective=policy")
    return policy_args + [f"{k}={str(v).lower() if isinstance(v, bool) else v}" for k, v in args.train_fields.items()]


def train(args: argparse.Namespace, row: str, seed: int, slots: threading.Semaphore) -> dict:
    """One row's training at one seed (reused when finished with this recipe); its folder and seconds."""
    folder = cell_folder(args, row, seed)
    train_dir = folder / "train"
    last = train_dir / "checkpoints" / f"{args.steps:06d}"
    policy_args = training_policy_args(args, row)
    extra = [f"--policy.path={args.pretrained}"] if row == "pretrained" else []
    seconds_file = folder / "train_seconds.json"
    if not last.is_dir():
        if train_dir.exists():
            raise RuntimeError(f"{train_dir} holds an unfinished run: remove it or resume it with lerobot-train")
        start = time.perf_counter()
        save = args.steps // 10 if args.checkpoint == "tail_average" else min(args.checkpoint_steps or [args.steps])
        run(train_command(CONFIG, args.data, train_dir, args.steps, repo_id=REPO_ID, seed=seed,
                          save_freq=save if args.steps % save == 0 else args.steps, policy_args=policy_args,
                          extra=extra),
            train_dir.with_suffix(".log"), threads=1, slots=slots)
        seconds_file.parent.mkdir(parents=True, exist_ok=True)
        seconds_file.write_text(json.dumps({"train_seconds": time.perf_counter() - start}))
    started_from = [f"pretrained_path={args.pretrained}"] if row == "pretrained" else []
    check_trained_with(last, training_recipe(CONFIG, args.data, policy_args + started_from))
    seconds = json.loads(seconds_file.read_text())["train_seconds"] if seconds_file.is_file() else None
    return {"folder": folder, "train_seconds": seconds}


def evaluate(args: argparse.Namespace, checkpoint: Path, out: Path, slots: threading.Semaphore) -> dict:
    """lerobot-eval of one checkpoint on each of `--tasks`, one process a task (`--jobs` at once; a finished task
    is reused): per task, each episode's record."""
    tasks = args.tasks
    with ThreadPoolExecutor(len(tasks)) as pool:
        done = dict(zip(tasks, pool.map(lambda task: evaluate_task(args, checkpoint, task, out / task, slots),
                                        tasks)))
    return {"per_task": {task: episodes for task, (episodes, _) in done.items()},
            "eval_seconds": sum(seconds for _, seconds in done.values())}


def evaluate_task(args: argparse.Namespace, checkpoint: Path, task: str, out: Path,
                  slots: threading.Semaphore) -> tuple[list[dict], float]:
    """One task's lerobot-eval (reused when finished): its episodes' records and the seconds it took."""
    info = out / "eval_info.json"
    log = out / "episodes.jsonl"
    if not info.is_file():
        if out.exists():
            import shutil

            shutil.rmtree(out)  # a cut-off evaluation: its episode log would count twice
        cmd = eval_command(checkpoint, ["--env.type=libero_rgbd", f"--env.task={task}", f"--env.episode_log={log}"],
                           args.episodes, out)
        cmd += [f"--policy.{k}={v}" for k, v in args.policy_fields.items()]
        if args.validate:
            cmd += ["--env.init_states=false", "--env.seed_offset=0", f"--seed={args.first_seed}"]
        with slots:
            start = time.perf_counter()
            run(cmd, out.with_suffix(".log"), threads=1)
            (out / "eval_seconds.json").write_text(json.dumps({"eval_seconds": time.perf_counter() - start}))
    episodes = [json.loads(line) for line in log.read_text().splitlines()]
    if len(episodes) != args.episodes or {e["task_name"] for e in episodes} != {task}:
        raise RuntimeError(f"{log}: expected {args.episodes} episodes of {task}, found "
                           f"{len(episodes)} of {sorted({e['task_name'] for e in episodes})}")
    return episodes, json.loads((out / "eval_seconds.json").read_text())["eval_seconds"]


def cell(args: argparse.Namespace, row: str, seed: int, slots: threading.Semaphore) -> dict:
    trained = train(args, row, seed, slots)
    steps = sorted(set(args.checkpoint_steps or []) | {args.steps}) if args.validate else [args.steps]
    results = {}
    for step in steps:
        checkpoint = trained["folder"] / "train" / "checkpoints" / f"{step:06d}" / "pretrained_model"
        if args.checkpoint == "tail_average":
            checkpoint = tail_average(trained["folder"] / "train")
        results[step] = evaluate(args, checkpoint, trained["folder"] / eval_folder_name(args, step), slots)
    return {"row": row, "seed": seed, "train_seconds": trained["train_seconds"], "steps": results}


def eval_folder_name(args: argparse.Namespace, step: int) -> str:
    name = f"validation_{args.first_seed}_{step:06d}" if args.validate else "eval"
    name += "".join(f"_{k}{v}" for k, v in args.policy_fields.items())
    return name + ("_tail_average" if args.checkpoint == "tail_average" else "")


def tail_average(train_dir: Path) -> Path:
    """The training's tail-average policy folder (written once, then reused)."""
    from lerobot_peract3d import checkpoint_average

    steps = checkpoint_average.tail_steps(checkpoint_average.saved_steps(train_dir))
    out = checkpoint_average.default_out(train_dir, steps)
    return out if (out / checkpoint_average.WEIGHTS).is_file() else checkpoint_average.average(train_dir, steps)


def summarize(cells: list[dict], args: argparse.Namespace) -> dict:
    """Per row and checkpoint step: per task successes over seeds (with Wilson intervals), means, steps used."""
    out: dict = {}
    for c in cells:
        for step, res in c["steps"].items():
            entry = out.setdefault(c["row"], {}).setdefault(str(step), {"seeds": {}, "tasks": {}})
            entry["seeds"][str(c["seed"])] = {
                "success_pct": 100 * float(np.mean([e["success"] for eps in res["per_task"].values() for e in eps])),
                "train_seconds": c["train_seconds"], "eval_seconds": res["eval_seconds"]}
            for task, eps in res["per_task"].items():
                t = entry["tasks"].setdefault(task, {"successes": 0, "episodes": 0, "after_limit": 0, "steps": []})
                t["successes"] += sum(e["success"] for e in eps)
                t["episodes"] += len(eps)
                t["after_limit"] += sum(e["success_after_limit"] for e in eps)
                t["steps"] += [e["success_step"] for e in eps if e["success"]]
    for row in out.values():
        for entry in row.values():
            for t in entry["tasks"].values():
                t["pct"] = 100 * t["successes"] / t["episodes"]
                t["wilson95"] = list(wilson(t["successes"], t["episodes"]))
                steps = t.pop("steps")
                t["median_control_steps"] = float(np.median(steps)) if steps else None
            pcts = [v["success_pct"] for v in entry["seeds"].values()]
            entry["mean_pct"] = float(np.mean(pcts))
            total = sum(t["successes"] for t in entry["tasks"].values())
            n = sum(t["episodes"] for t in entry["tasks"].values())
            entry["wilson95"] = list(wilson(total, n))
    summary = {"rows": out, "paired": paired(cells)}
    others = {f"{row} - {base}": p for row, base in PAIRS[1:] if (p := paired(cells, row, base))}
    if others:
        summary["paired_rows"] = others
    if args.baseline is not None:
        summary["against_baseline"] = against_baseline(cells, args.baseline)
        if pooled := against_baseline_pooled(cells, args.baseline):
            summary["against_baseline_pooled"] = pooled
    return summary


def paired(cells: list[dict], row: str = "masked", base: str = "PerAct") -> dict:
    """row - base (masked - PerAct by default) at the step both evaluated, over the seeds both have, episodes paired
    by seed, task and initial state (or placement seed): per task and over all tasks, and each seed alone over all
    tasks (points, 95% bootstrap interval)."""
    by = {(c["row"], c["seed"]): c for c in cells}
    seeds = sorted(s for (r, s) in by if r == row and (base, s) in by)
    steps = sorted({st for s in seeds for st in by[(row, s)]["steps"]} & {st for s in seeds for st in by[(base, s)]["steps"]})
    if not seeds or not steps:
        return {}
    step = steps[-1]

    def matrix(of_row: str, tasks: list[str], of_seeds=seeds) -> np.ndarray:  # (seeds, episodes) 0/1, fixed order
        return np.array([successes(by[(of_row, s)]["steps"][step]["per_task"], tasks)[1] for s in of_seeds])

    tasks = sorted(by[(row, seeds[0])]["steps"][step]["per_task"])
    rng = np.random.default_rng(0)
    out = {"step": str(step), "seeds": seeds, "all": paired_difference(matrix(row, tasks), matrix(base, tasks), rng)}
    out["tasks"] = {t: paired_difference(matrix(row, [t]), matrix(base, [t]), rng) for t in tasks}
    if len(seeds) > 1:
        out["per_seed"] = {str(s): paired_difference(matrix(row, tasks, [s]), matrix(base, tasks, [s]), rng)
                           for s in seeds}
    return out


def episode_key(e: dict) -> tuple:
    """What pairs two episodes: the task and its initial state (or placement seed, on validation)."""
    return (e["task_name"], e["init_state"] if e.get("init_state") is not None else e["seed"])


def successes(per_task: dict[str, list[dict]], tasks: list[str]) -> tuple[list[tuple], list[float]]:
    """One evaluation's episodes of `tasks` in a fixed order: their keys and 0/1 successes."""
    episodes = [e for t in tasks for e in sorted(per_task[t], key=episode_key)]
    return [episode_key(e) for e in episodes], [float(e["success"]) for e in episodes]


def baseline_matches(cells: list[dict], baseline: Path) -> list[tuple[dict, str, dict, dict, list[str]]]:
    """(cell, step, its result, the baseline's result on its tasks, the tasks) for each cell of this run that a
    committed report (`--baseline`) has at the same row, seed and step. The baseline's cell is read on this run's
    tasks (a partial run pairs on the tasks it has). Cells the baseline lacks are skipped; a task it lacks, or the
    same cell evaluated on other episodes, is an error."""
    old = {(c["row"], c["seed"]): c for c in json.loads(baseline.read_text())["cells"]}
    out = []
    for c in cells:
        for step, res in c["steps"].items():
            base = old.get((c["row"], c["seed"]), {}).get("steps", {}).get(str(step))
            if base is None:
                continue
            tasks = sorted(res["per_task"])
            if missing := sorted(set(tasks) - set(base["per_task"])):
                raise ValueError(f"{baseline}: {c['row']} seed {c['seed']} step {step} has no episodes of "
                                 f"{missing} (it has tasks {sorted(base['per_task'])})")
            base = {**base, "per_task": {t: base["per_task"][t] for t in tasks}}
            new_keys, _ = successes(res["per_task"], tasks)
            old_keys, _ = successes(base["per_task"], tasks)
            if new_keys != old_keys:
                raise ValueError(f"{baseline}: {c['row']} seed {c['seed']} step {step} was evaluated on other "
                                 "episodes than this run (tasks and initial states differ): nothing to pair")
            out.append((c, str(step), res, base, tasks))
    return out


def against_baseline(cells: list[dict], baseline: Path) -> list[dict]:
    """Each cell of this run minus its cell in `baseline` (`baseline_matches`), episodes paired by task and initial
    state: per task and over all tasks (points, 95% bootstrap interval)."""
    rng = np.random.default_rng(0)
    out = []
    for c, step, res, base, tasks in baseline_matches(cells, baseline):
        def diff(of_tasks: list[str]) -> dict:
            return paired_difference(np.array([successes(res["per_task"], of_tasks)[1]]),
                                     np.array([successes(base["per_task"], of_tasks)[1]]), rng)
        out.append({"row": c["row"], "seed": c["seed"], "step": step, "baseline": str(baseline),
                    "all": diff(tasks), "tasks": {t: diff([t]) for t in tasks}})
    return out


def against_baseline_pooled(cells: list[dict], baseline: Path) -> list[dict]:
    """Per row and step with two or more seeds in both runs: this run minus `baseline` over those seeds together
    (seeds resampled, then their paired episodes), per task and over all tasks."""
    groups: dict[tuple[str, str], list] = {}
    for match in baseline_matches(cells, baseline):
        groups.setdefault((match[0]["row"], match[1]), []).append(match)
    rng = np.random.default_rng(0)
    out = []
    for (row, step), matches in groups.items():
        if len(matches) < 2:
            continue
        tasks = sorted(set.intersection(*(set(m[4]) for m in matches)))

        def diff(of_tasks: list[str]) -> dict:
            return paired_difference(np.array([successes(m[2]["per_task"], of_tasks)[1] for m in matches]),
                                     np.array([successes(m[3]["per_task"], of_tasks)[1] for m in matches]), rng)
        out.append({"row": row, "seeds": sorted(m[0]["seed"] for m in matches), "step": step,
                    "baseline": str(baseline), "all": diff(tasks), "tasks": {t: diff([t]) for t in tasks}})
    return out


def markdown(summary: dict, args: argparse.Namespace) -> str:
    protocol = (f"fresh placements from seed {args.first_seed} (validation)" if args.validate
                else f"LIBERO's fixed initial states 0-{args.episodes - 1}")
    partial = "" if args.all_tasks else f", {len(args.tasks)} of the suite's ten tasks (a partial report)"
    policy = (", each training's tail average (its checkpoints of the last 40 % of the steps)"
              if args.checkpoint == "tail_average" else "")
    if args.train_fields:
        policy += ", trained with " + ", ".join(f"{k}={v}" for k, v in args.train_fields.items())
    if args.policy_fields:
        policy += ", decoded with " + ", ".join(f"{k}={v}" for k, v in args.policy_fields.items())
    lines = [f"# LIBERO-Goal, {args.demos} scripted demos a task, {args.steps} steps{policy}, {protocol}{partial}", ""]
    for row, by_step in summary["rows"].items():
        for step, entry in by_step.items():
            tasks = sorted(entry["tasks"])
            which = ", tail average" if args.checkpoint == "tail_average" else ""
            lines += [f"## {ROW_LABELS[row]} (reconstruction {ROW_MODES[row]}), step {step}{which}", "",
                      "| task | success % [Wilson 95%] | successes | after the limit | median control steps |",
                      "|---|---|---|---|---|"]
            for task in tasks:
                t = entry["tasks"][task]
                lo, hi = t["wilson95"]
                steps = "-" if t["median_control_steps"] is None else f"{t['median_control_steps']:.0f}"
                lines.append(f"| {task} | {t['pct']:.1f} [{lo:.0f}-{hi:.0f}] | {t['successes']}/{t['episodes']} | "
                             f"{t['after_limit']} | {steps} |")
            seeds = ", ".join(f"seed {s}: {v['success_pct']:.1f}" for s, v in entry["seeds"].items())
            lo, hi = entry["wilson95"]
            lines += ["", f"Average {entry['mean_pct']:.1f} % [{lo:.1f}-{hi:.1f}] ({seeds}).", ""]
    for name, p in [("masked - PerAct", summary["paired"]), *summary.get("paired_rows", {}).items()]:
        if not p:
            continue
        lines += [f"## Paired difference, {name} (step {p['step']}, training seeds {p['seeds']}, the same "
                  "episodes)", "", "| task | points [95% bootstrap] |", "|---|---|"]
        for task, d in list(p["tasks"].items()) + [("**all tasks**", p["all"])]:
            lo, hi = d["ci95"]
            lines.append(f"| {task} | {d['mean_points']:+.1f} [{lo:+.1f}, {hi:+.1f}] |")
        for seed, d in p.get("per_seed", {}).items():
            lo, hi = d["ci95"]
            lines.append(f"| all tasks, seed {seed} alone | {d['mean_points']:+.1f} [{lo:+.1f}, {hi:+.1f}] |")
        lines.append("")
    for b in summary.get("against_baseline", []) + summary.get("against_baseline_pooled", []):
        seeds = f"seed {b['seed']}" if "seed" in b else f"seeds {b['seeds']} together"
        lines += [f"## {ROW_LABELS[b['row']]} {seeds} step {b['step']}: this run - "
                  f"{b['baseline']} (the same row, seed and step, the same episodes)", "",
                  "| task | points [95% bootstrap] |", "|---|---|"]
        for task, d in list(b["tasks"].items()) + [("**all tasks**", b["all"])]:
            lo, hi = d["ci95"]
            lines.append(f"| {task} | {d['mean_points']:+.1f} [{lo:+.1f}, {hi:+.1f}] |")
        lines.append("")
    lines += ["## Published LIBERO-Goal figures (50 human demos a task, per-step actions, robosuite 1.4)", "",
              "| policy | success % | source |", "|---|---|---|"]
    lines += [f"| {name} | {pct} | {src} |" for name, (pct, src) in PUBLISHED.items()]
    return "\n".join(lines)


def plot(summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [(row, step, entry) for row, by_step in summary["rows"].items() for step, entry in by_step.items()]
    if not rows:
        return
    tasks = sorted(rows[0][2]["tasks"])
    fig, ax = plt.subplots(figsize=(12, 4.5))
    width = 0.8 / len(rows)
    for i, (row, step, entry) in enumerate(rows):
        pct = [entry["tasks"][t]["pct"] for t in tasks]
        err = np.array([[entry["tasks"][t]["pct"] - entry["tasks"][t]["wilson95"][0],
                         entry["tasks"][t]["wilson95"][1] - entry["tasks"][t]["pct"]] for t in tasks]).T
        ax.bar(np.arange(len(tasks)) + i * width, pct, width, yerr=err, capsize=2, label=f"{row} (step {step})")
    ax.set_xticks(np.arange(len(tasks)) + 0.4 - width / 2)
    ax.set_xticklabels([t.replace("_", " ") for t in tasks], rotation=30, ha="right", fontsize=7)
    ax.set_ylabel("success %")
    ax.set_ylim(0, 105)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_report(cells: list[dict], args: argparse.Namespace, record_seconds: float) -> None:
    summary = summarize(cells, args)
    args.report.parent.mkdir(parents=True, exist_ok=True)
    report = {"suite": SUITE, "tasks": args.tasks, "demos_per_task": args.demos, "steps": args.steps,
              "checkpoint": args.checkpoint, "policy_fields": args.policy_fields, "validate": args.validate, "first_seed": args.first_seed if args.validate else None,
              "episodes_per_task": args.episodes,
              "record_seconds": record_seconds, "published": PUBLISHED, "summary": summary,
              "cells": [{"row": c["row"], "seed": c["seed"], "train_seconds": c["train_seconds"],
                         "steps": {str(s): {"eval_seconds": r["eval_seconds"], "per_task": r["per_task"]}
                                   for s, r in c["steps"].items()}} for c in cells]}
    args.report.with_suffix(".json").write_text(json.dumps(report, indent=1))
    args.report.with_suffix(".md").write_text(markdown(summary, args) + "\n")
    plot(summary, args.report.with_suffix(".png"))


def main(argv=None) -> int:
    args = parse_args(argv)
    record_seconds = earlier_record_seconds(args.report) if args.report_only else record(args)
    slots, lock = threading.Semaphore(args.jobs), threading.Lock()
    cells: list[dict] = []

    def one(row: str, seed: int) -> None:
        result = cell(args, row, seed, slots)
        with lock:
            cells.append(result)
            write_report(sorted(cells, key=lambda c: (c["row"], c["seed"])), args, record_seconds)
            print(f"{row} seed {seed}: " + ", ".join(
                f"step {s} {100 * np.mean([e['success'] for eps in r['per_task'].values() for e in eps]):.1f} %"
                for s, r in result["steps"].items()), flush=True)

    if args.report_only:
        for row in args.rows:
            for seed in args.seeds:
                try:
                    cells.append(cell(args, row, seed, slots) if _finished(args, row, seed) else None)
                except RuntimeError:
                    pass
        write_report([c for c in cells if c], args, record_seconds)
        return 0
    with ThreadPoolExecutor(args.jobs) as pool:  # seed-major: an interrupted run holds whole seeds of each row
        for f in [pool.submit(one, row, seed) for seed in args.seeds for row in args.rows]:
            f.result()
    print(markdown(summarize(cells, args), args))
    return 0


def earlier_record_seconds(report: Path) -> float:
    """The recording time an earlier report of this run holds (a rewritten report keeps it), else 0."""
    path = report.with_suffix(".json")
    return float(json.loads(path.read_text()).get("record_seconds", 0.0)) if path.is_file() else 0.0


def _finished(args: argparse.Namespace, row: str, seed: int) -> bool:
    folder = cell_folder(args, row, seed)
    name = eval_folder_name(args, args.steps)
    return all((folder / name / task / "eval_info.json").is_file() for task in args.tasks)


if __name__ == "__main__":
    sys.exit(main())
