"""The paper's Table I in our world: three rows trained and evaluated on the six conditions, with intervals.

    python -m benchmarks.table1 --budget 0.05   # a quick run (minutes)
    python -m benchmarks.table1 --budget 1      # the full run

1. records 10 expert demos of `open_drawer` (seeds from 0, the drawers in turn: `--drawer cycle`, chosen on the
   validation seeds; `--drawer random` draws them as the paper did) unless the dataset is there, keeping PerAct's
   replay: the keyframes and every 10th frame (`conversion.record --frames keyframes`; `--frames
   keyframes-en-route` leaves out the replay frames already at their next keyframe);
2. trains each row with its `configs/` file (same seed and budget): PerAct (no reconstruction), full and masked
   reconstruction; `--budget` scales the configs' steps;
3. picks each row's checkpoint as the paper did, by success on the *training* episodes (the recorded seeds,
   replayed with `--env.seed_offset=0`), the later checkpoint on ties; reports (and does not use) the one the
   validation seeds would pick: closed-loop success on their poses, then their demos' offline keyframe error;
4. evaluates the chosen checkpoint on every condition with `lerobot-eval` on fixed eval seeds (from 101000 on),
   at least 25 episodes per cell at budget 1, and prints a Markdown table laid out like the paper's with each
   cell's Wilson 95% interval and the paper's figure beside it; writes table1.json and table1.png.
Every step is a real `conversion.record`, `lerobot-train` or `lerobot-eval` run; finished steps are reused.
`--policy-arg KEY=VALUE` evaluates the same trained rows with a policy field overridden (e.g. inference_shifts=1):
its evaluations and tables get their own names (`eval_<condition>_KEY=VALUE`, `table1_KEY=VALUE.json`).
`--train-arg KEY=VALUE` trains every row with a policy field overridden (`lerobot-train --policy.KEY=VALUE`, e.g.
aug_color_prob=0.5); a finished training is reused only if its saved configs hold every policy field that its
config file, `--train-arg` and the defaults give, and `--data`.
With `--jobs 2` every step runs on one thread and two run at once: while a row trains, the rows before it are
evaluated.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from benchmarks.common import (
    DEMO_AUGMENTATION_EVERY, REPO_ID, ROWS, TRAIN_SEED, VALIDATION_DATA, VALIDATION_DEMOS, VALIDATION_SEED,
    check_demo_drawers, check_trained_with, drawer_table, evaluate, per_drawer, record_demos, run, train_command,
    training_recipe, wilson,
)
from lerobot_peract3d.cards import PAPER_TABLE_I
from lerobot_peract3d.schema import CONDITIONS, DRAWER_MODES, EVAL_SEED_OFFSET
DEMOS = 10
SELECTION_CHECKPOINTS = 2  # checkpoints per row scored on the training episodes
EVAL_SEED = 1000  # lerobot-eval's --seed: episode i of a cell has seed EVAL_SEED_OFFSET + EVAL_SEED + i


def parse_args(argv) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.table1", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--budget", type=float, default=1.0, help="scales training steps and episodes (1 = full run)")
    ap.add_argument("--eval-episodes", type=int, default=None, help="episodes per cell (default max(2, 25 x budget))")
    ap.add_argument("--out", type=Path, default=Path("outputs/table1"))
    ap.add_argument("--data", type=Path, default=Path("data/open_drawer_cycle_keyframes"))
    ap.add_argument("--drawer", default="cycle", choices=list(DRAWER_MODES),
                    help="how the demos' drawers are chosen, if --data must be recorded (conversion.record --drawer)")
    ap.add_argument("--frames", default="keyframes", choices=("keyframes", "keyframes-en-route"),
                    help="the demos' stored frames, if --data must be recorded (conversion.record --frames); "
                         "keyframes-en-route leaves out the replay frames already at their next keyframe")
    ap.add_argument("--rows", nargs="+", default=list(ROWS), choices=list(ROWS))
    ap.add_argument("--conditions", nargs="+", default=list(CONDITIONS), choices=list(CONDITIONS))
    ap.add_argument("--jobs", type=int, default=2, choices=(1, 2),
                    help="2: two steps at once, one thread each (2-core CPU); 1: one step at a time, every thread")
    ap.add_argument("--policy-arg", action="append", default=[], metavar="KEY=VALUE",
                    help="override a policy config field in every evaluation, e.g. inference_shifts=1 (repeatable); "
                         "its evaluations go to their own folders, the trainings are shared")
    ap.add_argument("--train-arg", action="append", default=[], metavar="KEY=VALUE",
                    help="override a policy config field in every training, e.g. aug_color_prob=0.5 (repeatable)")
    return ap.parse_args(argv)


class Run:
    """One table1 run: its arguments, sizes and the slots its CLI steps share. Every training, evaluation and
    scoring step takes a slot (one core each with --jobs 2) and the rows run in threads, so the cores stay busy:
    while a row trains, the rows trained before it are evaluated."""

    def __init__(self, args: argparse.Namespace):
        self.args = args
        self.recipes = {row: training_recipe(ROWS[row][0], args.data, args.train_arg) for row in args.rows}
        self.eval_episodes = args.eval_episodes or max(2, round(25 * args.budget))
        self.select_episodes = max(2, round(DEMOS * args.budget))
        self.out = args.out / f"budget_{args.budget:g}"
        self.policy_args = tuple(args.policy_arg)
        self.tag = "".join(f"_{a}" for a in self.policy_args)  # evaluations with other policy args: other folders
        self.slots = threading.Semaphore(args.jobs)
        self.threads = 1 if args.jobs > 1 else None
        self.train_seeds: list[int] = []

    def evaluate(self, checkpoint: Path, condition: str, episodes: int, folder: Path, **kw) -> list[bool]:
        return evaluate(checkpoint, condition, episodes, folder.with_name(folder.name + self.tag),
                        threads=self.threads, policy_args=self.policy_args, slots=self.slots, **kw)

    def prepare_data(self) -> None:
        """The 10 training demos (recorded unless there, checked for the frames and drawers the command says) and
        the validation demos."""
        from conversion.dataset_format import frame_selection, recorded_seeds

        args = self.args
        record_demos(args.data, REPO_ID, TRAIN_SEED, DEMOS, args.drawer, args.frames, self.out / "record.log")
        if frame_selection(args.data) != (args.frames, DEMO_AUGMENTATION_EVERY):
            raise RuntimeError(f"{args.data} was recorded with frames {frame_selection(args.data)}, not --frames "
                               f"{args.frames} --every {DEMO_AUGMENTATION_EVERY}: remove it, pass another --data, or "
                               "pass the --frames it was recorded with")
        check_demo_drawers(args.data, args.drawer)
        self.train_seeds = recorded_seeds(args.data)
        record_demos(VALIDATION_DATA, "local/validation", VALIDATION_SEED, VALIDATION_DEMOS)

    def train_row(self, row: str) -> tuple[Path, int]:
        """The row's training (reused if it ran with the row's recipe): (its folder, its steps)."""
        config_path = ROWS[row][0]
        steps = max(10, round(self.recipes[row].steps * self.args.budget))
        train_dir = self.out / Path(config_path).stem / "train"
        if not (train_dir / "checkpoints" / f"{steps:06d}").is_dir():
            if train_dir.exists():
                raise RuntimeError(f"{train_dir} holds an unfinished run: remove it or resume it with lerobot-train")
            run(train_command(config_path, self.args.data, train_dir, steps,
                              save_freq=max(5, steps // SELECTION_CHECKPOINTS), policy_args=self.args.train_arg),
                train_dir.with_suffix(".log"), self.threads, self.slots)
        check_trained_with(train_dir / "checkpoints" / f"{steps:06d}", self.recipes[row])
        return train_dir, steps

    def select_checkpoint(self, row: str, train_dir: Path) -> list[tuple[int, int, Path]]:
        """The paper's model selection: (success on the training episodes, step, folder) of each checkpoint, the
        chosen one (best success, the later on ties) first."""
        stem = train_dir.parent.name
        candidates = sorted(p for p in (train_dir / "checkpoints").iterdir() if p.name.isdigit())
        with ThreadPoolExecutor(len(candidates)) as pool:  # each lerobot-eval is its own process, in a slot
            runs = [pool.submit(self.evaluate, ckpt / "pretrained_model", "open_drawer", self.select_episodes,
                                self.out / stem / f"select_{ckpt.name}", seed=self.train_seeds[0], seed_offset=0)
                    for ckpt in candidates]
        scored = sorted(((sum(r.result()), int(ckpt.name), ckpt) for r, ckpt in zip(runs, candidates)), reverse=True)
        best_success, best_step, _ = scored[0]
        print(f"{row}: checkpoint step {best_step} chosen, {best_success}/{self.select_episodes} on training "
              f"episodes (of {[(s, n) for n, s, _ in sorted(scored, key=lambda x: x[1])]})", flush=True)
        return scored

    def validation_pick(self, row: str, scored: list[tuple[int, int, Path]]) -> tuple[int, dict]:
        """Reported, not used: the checkpoint the validation seeds would pick, by closed-loop success on their
        cabinet poses (as many episodes as the selection), then by the offline keyframe error on their demos."""
        stem = scored[0][2].parents[1].parent.name
        with ThreadPoolExecutor(len(scored)) as pool:
            val_runs = [pool.submit(self.evaluate, ckpt / "pretrained_model", "open_drawer", self.select_episodes,
                                    self.out / stem / f"validation_success_{ckpt.name}", seed=VALIDATION_SEED,
                                    seed_offset=0) for _, _, ckpt in scored]
        validation = {}
        for (_, n, ckpt), val_run in zip(scored, val_runs):
            js = self.out / stem / f"validation_{ckpt.name}{self.tag}.json"
            if not js.is_file():
                run([sys.executable, "-m", "benchmarks.generalization", "--checkpoint", str(ckpt / "pretrained_model"),
                     "--json", str(js), "--train-data", str(self.args.data)]
                    + [f"--policy-arg={a}" for a in self.policy_args], js.with_suffix(".log"), self.threads, self.slots)
            validation[n] = {**json.loads(js.read_text())["all"], "successes": sum(val_run.result()),
                             "episodes": self.select_episodes}
        pick = max(validation, key=lambda n: (validation[n]["successes"], -validation[n]["position_cm_median"], n))
        print(f"{row}: the validation seeds would pick step {pick} ("
              + ", ".join(f"{n}: {v['successes']}/{v['episodes']}, {v['position_cm_median']:.1f} cm"
                          for n, v in validation.items()) + ")", flush=True)
        return pick, validation

    def evaluate_cells(self, row: str, checkpoint: Path) -> tuple[dict, dict]:
        """Table I's cells of one row: success per condition on the evaluation seeds, with Wilson intervals."""
        stem, paper = Path(ROWS[row][0]).stem, PAPER_TABLE_I[ROWS[row][1]][1]
        with ThreadPoolExecutor(len(self.args.conditions)) as pool:
            runs = {c: pool.submit(self.evaluate, checkpoint / "pretrained_model", c, self.eval_episodes,
                                   self.out / stem / f"eval_{c}", seed=EVAL_SEED) for c in self.args.conditions}
        cells, by_condition = {}, {}
        for condition in self.args.conditions:
            ok = by_condition[condition] = runs[condition].result()
            lo, hi = wilson(sum(ok), len(ok))
            cells[condition] = {"successes": sum(ok), "episodes": len(ok), "pc_success": 100 * sum(ok) / len(ok),
                                "wilson95": [round(lo, 1), round(hi, 1)],
                                "paper": paper[CONDITIONS.index(condition)]}
        return cells, by_condition

    def row(self, row: str) -> dict:
        train_dir, steps = self.train_row(row)
        scored = self.select_checkpoint(row, train_dir)
        pick, validation = self.validation_pick(row, scored)
        cells, by_condition = self.evaluate_cells(row, scored[0][2])
        return {"config": ROWS[row][0], "steps": steps, "chosen_step": scored[0][1],
                "selection": {str(n): s for s, n, _ in sorted(scored, key=lambda x: x[1])}, "validation_pick": pick,
                "validation": {str(n): v for n, v in validation.items()}, "cells": cells,
                "per_drawer": per_drawer(by_condition, EVAL_SEED_OFFSET + EVAL_SEED)}

    def rows_in_threads(self) -> dict:
        results, failures = {}, {}

        def job(row: str) -> None:
            try:
                results[row] = self.row(row)
            except Exception as e:  # reported below, after the other rows finish
                failures[row] = e

        threads = [threading.Thread(target=job, args=(row,)) for row in self.args.rows]
        for thread in threads:  # a row asks for evaluation slots only after its training, so trainings go first
            thread.start()
        for thread in threads:
            thread.join()
        if failures:
            raise RuntimeError("table1 failed for " + "; ".join(f"{row}: {e}" for row, e in failures.items()))
        return {row: results[row] for row in self.args.rows}

    def write_outputs(self, results: dict, seconds: float) -> list[Path]:
        table = markdown(results, self.args.conditions)
        print("\n" + table)
        summary = {"budget": self.args.budget, "policy_args": list(self.policy_args),
                   "train_args": list(self.args.train_arg), "eval_episodes_per_cell": self.eval_episodes,
                   "train_seeds": self.train_seeds, "selection_episodes": self.select_episodes,
                   "seconds": round(seconds), "rows": results}
        self.out.mkdir(parents=True, exist_ok=True)
        written = [self.out / f"table1{self.tag}.{ext}" for ext in ("json", "md", "png")]
        written[0].write_text(json.dumps(summary, indent=2))
        written[1].write_text(table + "\n")
        plot(results, self.args.conditions, written[2])
        return written


def main(argv=None) -> int:
    start = time.perf_counter()
    table = Run(parse_args(argv))
    table.prepare_data()
    results = table.rows_in_threads()
    written = table.write_outputs(results, time.perf_counter() - start)
    print(f"\nwrote {', '.join(map(str, written))} ({time.perf_counter() - start:.0f} s)")
    return 0


def markdown(results: dict, conditions: list[str]) -> str:
    head = "| model | " + " | ".join(conditions) + " | average |"
    lines = [head, "|" + "---|" * (len(conditions) + 2)]
    for row, r in results.items():
        cells, ours, theirs = [], [], []
        for c in conditions:
            cell = r["cells"][c]
            lo, hi = cell["wilson95"]
            cells.append(f"{cell['pc_success']:.0f} [{lo:.0f}–{hi:.0f}] (paper {cell['paper']})")
            ours.append(cell["pc_success"])
            theirs.append(cell["paper"])
        lines.append(f"| {row} | " + " | ".join(cells) +
                     f" | {sum(ours) / len(ours):.1f} (paper {sum(theirs) / len(theirs):.1f}) |")
    n = next(iter(results.values()))["cells"][conditions[0]]["episodes"] if results else 0
    lines.append(f"\nSuccess %, {n} episodes per cell, [Wilson 95% interval], the paper's Table I figure in brackets.")
    if all("per_drawer" in r for r in results.values()):
        lines += ["", "Successes by the episode's target drawer, pooled over the conditions:", "",
                  drawer_table(results)]
    return "\n".join(lines)


def plot(results: dict, conditions: list[str], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(11, 4.5))
    width = 0.8 / max(1, len(results))
    x = np.arange(len(conditions))
    for i, (row, r) in enumerate(results.items()):
        vals = np.array([r["cells"][c]["pc_success"] for c in conditions])
        lo = np.array([r["cells"][c]["wilson95"][0] for c in conditions])
        hi = np.array([r["cells"][c]["wilson95"][1] for c in conditions])
        ax.bar(x + i * width, vals, width, yerr=[vals - lo, hi - vals], capsize=3, label=row)
        ax.scatter(x + i * width, [r["cells"][c]["paper"] for c in conditions], marker="_", s=200, color="k",
                   zorder=3, label="paper" if i == 0 else None)
    ax.set_xticks(x + width * (len(results) - 1) / 2, conditions, rotation=15)
    ax.set_ylabel("success %")
    ax.set_ylim(0, 105)
    ax.legend(fontsize=8)
    ax.set_title("Open drawer: success per condition, Wilson 95% intervals (black: the paper's Table I)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    sys.exit(main())
