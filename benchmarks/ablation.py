"""Does masked 3D reconstruction help? Settings x rows x training seeds, closed loop on the validation seeds.

    python -m benchmarks.ablation --settings three_demos --seeds 1000 1001 1002     # one setting, 9 cells
    python -m benchmarks.ablation --settings paper recipe three_demos --jobs 2       # the whole grid
    python -m benchmarks.ablation --report-only --report docs/results/ablation      # the report of what finished

A cell is one real `lerobot-train` of a row's `configs/` file with the setting's policy fields and training seed,
then `lerobot-eval` of its last checkpoint on every condition, on the validation seeds (`--episodes` from 1000,
`--env.seed_offset=0`: never the evaluation seeds), then `benchmarks.reconstruction_quality` on the validation
demos. Every step runs on one thread, `--jobs` at once; finished steps are reused (a reused training must hold the
cell's recipe: table1's check). After each cell the report is rewritten (`--report`.json / .md / .png) from every
finished cell under `--out` and every finished cell of an earlier report (`--reuse`, default the committed
docs/results/ablation.json, refused if its settings differ from today's), so an interrupted grid keeps what it
finished and several processes can share `--out` on disjoint cells; a progress line per cell gives the time it
took and an ETA. `--train-arg KEY=VALUE` trains every cell with a policy field overridden (a candidate recipe);
a finished cell is reused only by a run whose recipe for it is the one it recorded (cells of older code: the
defaults of their time).

The report: success per cell and condition; per setting, each row's mean and range over seeds; the paired
difference of each reconstruction row against PerAct (same training seeds, same episode seeds) with a 95%
bootstrap interval (training seeds resampled, then the paired episodes within each), and the seeds a 5-point
difference would need (80% power, two-sided 5%, from the spread of the per-seed differences).
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import shutil
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from benchmarks.common import (
    OLD_DEFAULTS, REPO_ID, ROWS, SUMMARY_EFFECT_POINTS, TRAIN_SEED, VALIDATION_DATA, VALIDATION_DEMOS, VALIDATION_SEED,
    check_trained_with, evaluate, paired_difference, recipe_differences, recipe_fields, record_demos, run,
    train_command, training_recipe, verdict,
)
from lerobot_peract3d.schema import CONDITIONS

BASELINE = "PerAct"
# docs/results/decision_rules/decision_rule_ablation.txt, written before the grid ran
SEEDS_TO_READ = 3  # a setting is read only once every row has this many training seeds
SATURATED_PCT = 95.0  # every row's mean at or above it: no row can pull ahead


@dataclass(frozen=True)
class Setting:
    """One protocol: the demos trained on and the policy fields that differ from the rows' configs."""

    description: str
    demos: int  # training demos, seeds from 0, drawers in turn (top, middle, bottom)
    policy: dict = field(default_factory=dict)  # --policy.KEY=VALUE for every row
    steps: int = 2500

    def data(self) -> Path:
        return Path(f"data/open_drawer_cycle{self.demos}_keyframes")


PAPER_PROTOCOL = {"aug_color_prob": 0.0, "aug_finger_m": 0.0, "mask_scope": "input", "inference_shifts": 1,
                  "translation_window_cm": 0.0}
SETTINGS = {
    "paper": Setting("the paper's protocol: SE(3) augmentation only, masking at the input, argmax translation, "
                     "10 demos", 10, PAPER_PROTOCOL),
    "three_demos": Setting("the current recipe from 3 demos, one per drawer", 3),
    "recipe": Setting("the current recipe, 10 demos", 10),
}


@dataclass(frozen=True)
class Cell:
    setting: str
    row: str
    seed: int

    def folder(self, out: Path) -> Path:
        return out / self.setting / Path(ROWS[self.row][0]).stem / f"seed{self.seed}"


def train_args(setting: Setting, steps: int) -> list[str]:
    """The policy overrides of a cell's training: the setting's fields, and the cosine decay over its steps."""
    return [f"{k}={v}" for k, v in setting.policy.items()] + [f"scheduler_decay_steps={steps}"]


def cell_policy_args(setting: str, budget: float, overrides: tuple[str, ...] = ()) -> list[str]:
    """The policy overrides ("KEY=VALUE") a cell of this setting trains with: the setting's, then --train-arg."""
    return train_args(SETTINGS[setting], cell_steps(setting, budget)) + list(overrides)


@functools.lru_cache(maxsize=None)
def cell_recipe(setting: str, row: str, budget: float, overrides: tuple[str, ...] = ()):
    """The TrainPipelineConfig a cell of this setting and row trains with (`overrides`: --train-arg)."""
    return training_recipe(ROWS[row][0], SETTINGS[setting].data(), cell_policy_args(setting, budget, overrides))


def recipe_mismatch(cell_result: dict, budget: float, overrides: list[str]) -> dict:
    """The policy fields a finished cell trained otherwise than this run's recipe for it, as it trained them ({}:
    the same). A cell without its recorded recipe (older code) trained the rows' files of its time: today's fields
    but for the defaults that changed since (common.OLD_DEFAULTS)."""
    recipe = cell_recipe(cell_result["setting"], cell_result["row"], budget, tuple(overrides))
    recorded = cell_result.get("recipe", {**recipe_fields(recipe), **OLD_DEFAULTS})
    return recipe_differences(recorded, recipe)


def cell_steps(setting: str, budget: float) -> int:
    """A cell's training steps: the setting's, scaled by --budget."""
    return max(10, round(SETTINGS[setting].steps * budget))


def is_finished_as_asked(cell_result: dict, args: argparse.Namespace) -> bool:
    """A finished cell of this run's budget and training recipe, with --episodes episodes of every condition asked
    for."""
    return (cell_result["steps"] == cell_steps(cell_result["setting"], args.budget)
            and all(len(cell_result["successes"].get(c, [])) == args.episodes for c in args.conditions)
            and not recipe_mismatch(cell_result, args.budget, args.train_arg))


def reported_cells(args: argparse.Namespace) -> list[dict]:
    """The finished cells of an earlier report (--reuse), as asked, whose setting is still the one that report ran
    (a report of another setting is refused; its cells of another training recipe are left out, and said)."""
    if args.reuse is None or not args.reuse.is_file():
        return []
    report = json.loads(args.reuse.read_text())
    cut = [{**c, "successes": {k: v[:args.episodes] for k, v in c["successes"].items()}} for c in report["cells"]]
    cells = [c for c in cut if c["setting"] in SETTINGS and is_finished_as_asked(c, args)]
    for setting in {c["setting"] for c in cells}:
        if report["settings"].get(setting) != json.loads(json.dumps(SETTINGS[setting].__dict__)):
            raise RuntimeError(f"{args.reuse} ran setting {setting!r} as {report['settings'].get(setting)}, not as "
                               f"{SETTINGS[setting].__dict__} now: pass another --reuse")
        if report["validation_seed"] != VALIDATION_SEED:
            raise RuntimeError(f"{args.reuse} holds validation seeds from {report['validation_seed']}, not "
                               f"{VALIDATION_SEED}: pass another --reuse")
    other = {(c["setting"], c["row"]) for c in cut if c["setting"] in SETTINGS} - {(c["setting"], c["row"])
                                                                                 for c in cells}
    for setting, row in sorted(other):
        print(f"{args.reuse}: its {setting} / {row} cells are not this run's (another recipe, budget or episodes): "
              "not reused", flush=True)
    return [{**c, "successes": {k: c["successes"][k] for k in args.conditions}} for c in cells]


def reusable_cell(cell: Cell, args: argparse.Namespace, reported: list[dict]) -> dict | None:
    """The cell's results when an earlier process (under --out) or an earlier report finished it as asked."""
    result_json = cell.folder(args.out) / "cell.json"
    if result_json.is_file():
        done = json.loads(result_json.read_text())
        if is_finished_as_asked(done, args):
            return done
    return next((c for c in reported if (c["setting"], c["row"], c["seed"]) == (cell.setting, cell.row, cell.seed)),
                None)


def run_cell(cell: Cell, args: argparse.Namespace, slots: threading.Semaphore) -> dict:
    """Train, evaluate and score one unfinished cell (each step reused when done); its results as a dict."""
    setting = SETTINGS[cell.setting]
    steps = cell_steps(cell.setting, args.budget)
    folder = cell.folder(args.out)
    result_json = folder / "cell.json"
    config = ROWS[cell.row][0]
    policy_args = cell_policy_args(cell.setting, args.budget, tuple(args.train_arg))
    recipe = cell_recipe(cell.setting, cell.row, args.budget, tuple(args.train_arg))
    train_dir = folder / "train"
    last = train_dir / "checkpoints" / f"{steps:06d}"
    start = time.perf_counter()
    train_seconds = None
    if not last.is_dir():
        if train_dir.exists():  # a cell cut off mid-training (it saves its last step only): train it again
            print(f"{train_dir}: unfinished training, started again", flush=True)
            shutil.rmtree(train_dir)
        run(train_command(config, setting.data(), train_dir, steps, save_freq=args.save_freq, seed=cell.seed,
                          policy_args=policy_args),
            train_dir.with_suffix(".log"), threads=1, slots=slots)
        train_seconds = time.perf_counter() - start
    check_trained_with(last, recipe)
    model = last / "pretrained_model"
    trained_seed = json.loads((model / "train_config.json").read_text())["seed"]
    if trained_seed != cell.seed:
        raise RuntimeError(f"{model} was trained with seed {trained_seed}, not {cell.seed}: remove its run")
    # inference fields of the setting (shifts, window) are in the trained config already
    successes = {c: evaluate(model, c, args.episodes, folder / f"eval_{c}", seed=VALIDATION_SEED, seed_offset=0,
                             threads=1, slots=slots) for c in args.conditions}
    quality_json = folder / "reconstruction_quality.json"
    if not quality_json.is_file():
        run([sys.executable, "-m", "benchmarks.reconstruction_quality", str(model), "--demos",
             str(args.quality_demos), "--json", str(quality_json)], folder / "reconstruction_quality.log",
            threads=1, slots=slots)
    result = {"setting": cell.setting, "row": cell.row, "seed": cell.seed, "steps": steps, "train_args": args.train_arg,
              "recipe": recipe_fields(recipe),
              "train_seconds": train_seconds, "cell_seconds": time.perf_counter() - start,
              "successes": {c: [bool(s) for s in ok] for c, ok in successes.items()},
              "reconstruction_quality": json.loads(quality_json.read_text())}
    result_json.write_text(json.dumps(result, indent=2))
    return result


def finished_cells(args: argparse.Namespace, reported: list[dict]) -> list[dict]:
    """Every finished cell under --out with these episodes and conditions, from this run or another (several
    ablation processes may share --out on disjoint cells: the report holds them all), and those of the earlier
    report that --out lacks."""
    cells = []
    for path in sorted(args.out.glob("*/*/seed*/cell.json")):
        c = json.loads(path.read_text())
        if is_finished_as_asked(c, args):
            cells.append({**c, "successes": {k: c["successes"][k] for k in args.conditions}})
    have = {(c["setting"], c["row"], c["seed"]) for c in cells}
    return cells + [c for c in reported if (c["setting"], c["row"], c["seed"]) not in have]


def success_matrix(cells: list[dict], setting: str, row: str, seeds: list[int], conditions: list[str]) -> np.ndarray:
    """(seeds, conditions x episodes) 0/1 successes of one row, seeds and episodes in a fixed order."""
    by_seed = {c["seed"]: c for c in cells if c["setting"] == setting and c["row"] == row}
    return np.array([[s for cond in conditions for s in by_seed[seed]["successes"][cond]] for seed in seeds],
                    dtype=float)


def summarize(cells: list[dict], conditions: list[str]) -> dict:
    out = {}
    for setting in dict.fromkeys(c["setting"] for c in cells):
        rng = np.random.default_rng(0)  # per setting: cells of another setting do not move its intervals
        rows = {r: sorted(c["seed"] for c in cells if c["setting"] == setting and c["row"] == r) for r in ROWS}
        entry = {"description": SETTINGS[setting].description, "rows": {}, "paired": {}}
        for r, seeds in rows.items():
            if seeds:
                m = success_matrix(cells, setting, r, seeds, conditions)
                pct = 100 * m.mean(1)
                entry["rows"][r] = {"seeds": seeds, "success_pct": [float(x) for x in pct], "mean": float(pct.mean()),
                                    "min": float(pct.min()), "max": float(pct.max())}
        for r in ROWS:
            if r == BASELINE:
                continue
            common = sorted(set(rows[r]) & set(rows[BASELINE]))
            if common:
                entry["paired"][r] = {"seeds": common, **paired_difference(
                    success_matrix(cells, setting, r, common, conditions),
                    success_matrix(cells, setting, BASELINE, common, conditions), rng)}
        entry["reading"] = reading(entry)
        out[setting] = entry
    return out


def reading(entry: dict) -> dict:
    """The decision rule applied to one setting's summary: 'partial' (too few seeds, nothing is read),
    'saturated', or per reconstruction row 'helps' / 'hurts' / 'no difference we can detect' by its interval."""
    rows = entry["rows"]
    if any(len(rows.get(r, {}).get("seeds", [])) < SEEDS_TO_READ for r in ROWS):
        return {"status": "partial", "rows": {}}
    if all(v["mean"] >= SATURATED_PCT for v in rows.values()):
        return {"status": "saturated", "rows": {}}
    return {"status": "read", "rows": {r: verdict(p["ci95"]) for r, p in entry["paired"].items()}}


def markdown(cells: list[dict], summary: dict, conditions: list[str], episodes: int) -> str:
    lines = [f"Closed loop on the validation seeds {VALIDATION_SEED}-{VALIDATION_SEED + episodes - 1} "
             f"(`--env.seed_offset=0`), {episodes} episodes per condition; successes per cell.", "",
             "| setting | row | seed | " + " | ".join(conditions) + " | total | hidden IoU | visible IoU "
             "| hidden RGB err | train min |", "|" + "---|" * (len(conditions) + 8)]
    for c in sorted(cells, key=lambda c: (c["setting"], list(ROWS).index(c["row"]), c["seed"])):
        q = c["reconstruction_quality"]
        iou = [f"{q[k]['occupancy_iou']:.2f}" if k in q else "-" for k in ("hidden", "visible")]
        rgb = f"{q['hidden']['rgb_error']:.3f}" if "hidden" in q else "-"
        total = sum(sum(v) for v in c["successes"].values())
        minutes = (f"{c['train_seconds'] / 60:.0f}" if c.get("train_seconds") else
                   "committed" if c.get("source") else "reused")
        lines.append(f"| {c['setting']} | {c['row']} | {c['seed']} | "
                     + " | ".join(str(sum(c["successes"][k])) for k in conditions)
                     + f" | {total}/{episodes * len(conditions)} | {iou[0]} | {iou[1]} | {rgb} | {minutes} |")
    lines += ["", "Per setting: each row's success over its seeds, and the paired difference against PerAct "
              "(points; 95% bootstrap interval over training seeds and paired episodes).", ""]
    for setting, entry in summary.items():
        lines += [f"**{setting}**: {entry['description']}", ""]
        read = entry["reading"]
        if read["status"] == "partial":
            lines.append(f"- by the rule: partial (fewer than {SEEDS_TO_READ} seeds of some row), nothing is read yet")
        elif read["status"] == "saturated":
            lines.append(f"- by the rule: saturated (every row >= {SATURATED_PCT:g}%), no row can pull ahead")
        else:
            lines += [f"- by the rule: {r} {v}" for r, v in read["rows"].items()]
        for r, v in entry["rows"].items():
            lines.append(f"- {r}: mean {v['mean']:.1f}% over seeds {v['seeds']} (range {v['min']:.1f}-{v['max']:.1f})")
        for r, p in entry["paired"].items():
            need = p[f"seeds_for_{SUMMARY_EFFECT_POINTS:g}_points"]
            lines.append(f"- {r} - PerAct: {p['mean_points']:+.1f} points [{p['ci95'][0]:+.1f}, {p['ci95'][1]:+.1f}] "
                         f"over {len(p['seeds'])} seeds (per seed {', '.join(f'{x:+.1f}' for x in p['per_seed_points'])}); "
                         f"seeds for a {SUMMARY_EFFECT_POINTS:g}-point difference: {need if need is not None else 'n/a'}")
        lines.append("")
    return "\n".join(lines)


def plot(summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 4))
    ticks, labels = [], []
    for i, (setting, entry) in enumerate(summary.items()):
        base = i * (len(ROWS) + 1)
        seeds = sorted({s for v in entry["rows"].values() for s in v["seeds"]})
        for seed in seeds:  # one training seed across the rows: the pairing the differences use
            xs, ys = zip(*[(base + j, v["success_pct"][v["seeds"].index(seed)])
                           for j, v in enumerate(entry["rows"].get(r) for r in ROWS) if v and seed in v["seeds"]])
            ax.plot(xs, ys, color="0.8", lw=0.8, zorder=1)
        for j, r in enumerate(ROWS):
            if r not in entry["rows"]:
                continue
            x = base + j
            v = entry["rows"][r]
            ax.scatter([x] * len(v["success_pct"]), v["success_pct"], color=f"C{j}", zorder=3,
                       label=r if i == 0 else None)
            ax.hlines(v["mean"], x - 0.3, x + 0.3, color=f"C{j}")
            ticks.append(x)
            labels.append(f"{setting}\n{r.replace('w/ ', '').replace(' Reconstruction', '')}")
    ax.set_xticks(ticks, labels, fontsize=7)
    ax.set_ylabel("validation success % (one point per training seed)")
    ax.set_title("grey lines join one training seed's rows", fontsize=8)
    ax.set_ylim(0, 102)
    ax.legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def write_report(cells: list[dict], args: argparse.Namespace) -> None:
    summary = summarize(cells, args.conditions)
    args.report.parent.mkdir(parents=True, exist_ok=True)
    report = {"episodes_per_condition": args.episodes, "validation_seed": VALIDATION_SEED, "budget": args.budget,
              "train_args": args.train_arg,
              "conditions": args.conditions,
              "settings": {s: SETTINGS[s].__dict__ for s in dict.fromkeys(c["setting"] for c in cells)},
              "cells": cells, "summary": summary}
    args.report.with_suffix(".json").write_text(json.dumps(report, indent=2))
    args.report.with_suffix(".md").write_text(markdown(cells, summary, args.conditions, args.episodes) + "\n")
    plot(summary, args.report.with_suffix(".png"))


def eta_seconds(ran_seconds: list[float], left: int, jobs: int) -> float:
    """The cells left, `jobs` at a time, at the mean time of the cells this process ran (reused ones take none).

    Wall time per finished cell would read twice too long when the first of two parallel cells finishes.
    """
    return sum(ran_seconds) / len(ran_seconds) * math.ceil(left / jobs)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.ablation", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    ap.add_argument("--rows", nargs="+", default=list(ROWS), choices=list(ROWS))
    ap.add_argument("--seeds", nargs="+", type=int, default=[1000, 1001, 1002], help="training seeds")
    ap.add_argument("--episodes", type=int, default=10, help="validation episodes per condition (seeds from 1000)")
    ap.add_argument("--conditions", nargs="+", default=list(CONDITIONS), choices=list(CONDITIONS))
    ap.add_argument("--budget", type=float, default=1.0, help="scales every setting's training steps")
    ap.add_argument("--quality-demos", type=int, default=10, help="validation demos the reconstruction is scored on")
    ap.add_argument("--jobs", type=int, default=2, help="steps at once, one thread each")
    ap.add_argument("--save-freq", type=int, default=None,
                    help="a checkpoint every this many training steps (default: the last only)")
    ap.add_argument("--train-arg", action="append", default=[], metavar="KEY=VALUE",
                    help="a policy field every cell trains with (lerobot-train --policy.KEY=VALUE); repeatable")
    ap.add_argument("--out", type=Path, default=Path("outputs/ablation"))
    ap.add_argument("--report", type=Path, default=Path("outputs/ablation/ablation"),
                    help="path stem of the report (.json, .md, .png)")
    ap.add_argument("--reuse", type=Path, default=Path("docs/results/ablation.json"),
                    help="an earlier report whose finished cells are taken as they are (a missing file: none)")
    ap.add_argument("--report-only", action="store_true",
                    help="rewrite the report from the finished cells under --out and run nothing")
    args = ap.parse_args(argv)
    if args.episodes > VALIDATION_DEMOS * 2:
        ap.error(f"--episodes {args.episodes}: the validation seeds hold {2 * VALIDATION_DEMOS} episodes")
    if BASELINE not in args.rows and len(args.rows) > 1:
        ap.error(f"--rows must include {BASELINE}: the differences are paired against it (one row alone: its cells "
                 "and no difference)")
    if args.report_only:
        write_report(finished_cells(args, reported_cells(args)), args)
        return 0
    for name in args.settings:
        s = SETTINGS[name]
        record_demos(s.data(), REPO_ID, TRAIN_SEED, s.demos, "cycle", log=args.out / f"record_{s.demos}.log")
    record_demos(VALIDATION_DATA, "local/validation", VALIDATION_SEED, VALIDATION_DEMOS,
                 log=args.out / "record_validation.log")

    # seed-major: an interrupted grid holds whole seeds of every setting, each row paired with PerAct
    grid = [Cell(s, r, seed) for seed in args.seeds for s in args.settings for r in args.rows]
    reported = reported_cells(args)
    reused = {cell: done for cell in grid if (done := reusable_cell(cell, args, reported)) is not None}
    to_run = [cell for cell in grid if cell not in reused]
    print(f"grid: {len(grid)} cells, {len(reused)} already finished, {len(to_run)} to run", flush=True)

    def progress(n: int, cell: Cell, result: dict) -> str:
        total = sum(sum(v) for v in result["successes"].values())
        return (f"[{n}/{len(grid)}] {cell.setting} / {cell.row} / seed {cell.seed}: "
                f"{total}/{args.episodes * len(args.conditions)}")

    for n, (cell, result) in enumerate(reused.items(), 1):
        print(f"{progress(n, cell, result)}, reused", flush=True)
    ran_seconds: list[float] = []
    slots, lock, start = threading.Semaphore(args.jobs), threading.Lock(), time.perf_counter()

    def one(cell: Cell) -> None:
        result = run_cell(cell, args, slots)
        with lock:
            write_report(finished_cells(args, reported), args)
            ran_seconds.append(result["cell_seconds"])
            elapsed = time.perf_counter() - start
            eta = eta_seconds(ran_seconds, len(to_run) - len(ran_seconds), args.jobs)
            print(f"{progress(len(reused) + len(ran_seconds), cell, result)} in {result['cell_seconds'] / 60:.0f} "
                  f"min; {elapsed / 60:.0f} min so far, ETA {eta / 60:.0f} min", flush=True)

    with ThreadPoolExecutor(args.jobs) as pool:
        for f in [pool.submit(one, cell) for cell in to_run]:
            f.result()
    everything = finished_cells(args, reported)
    write_report(everything, args)
    print(markdown(everything, summarize(everything, args.conditions), args.conditions, args.episodes))
    print(f"grid: {len(grid)} cells in {(time.perf_counter() - start) / 60:.0f} min")
    return 0


if __name__ == "__main__":
    sys.exit(main())
