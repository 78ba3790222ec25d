"""Does pretraining the masked reconstruction on unlabeled RGB-D frames make a 3-demo policy better?

    python -m benchmarks.pretraining                          # record, pretrain, fine-tune, evaluate (resumes)
    python -m benchmarks.pretraining --seeds 1002             # one fine-tune (several processes share --out)
    python -m benchmarks.pretraining --report-only            # the report of what finished

1. records `--placements` unlabeled placements of the training appearance (`conversion.record --unlabeled`, seeds
   from `--first-placement`: none is a demo, validation or evaluation seed), unless the dataset is there, and the
   ablation's 3-demo set and the validation demos;
2. pretrains once: `lerobot-train --config_path=configs/pretrain_drawer.json` (objective "pretrain"), seed 1000;
3. fine-tunes at each training seed (`--seeds`): `lerobot-train --config_path=configs/masked_reconstruction.json
   --policy.path=<pretrained> --policy.objective=policy` on the 3-demo set, the recipe's 2500 steps;
4. evaluates each as the ablation's cells (6 conditions x validation seeds 1000-1009, `--env.seed_offset=0`) and
   scores the reconstruction of the pretrained and of each fine-tuned checkpoint on the validation demos;
5. reports (`--report` .json / .md) each seed's successes beside the ablation's committed 3-demo PerAct and masked
   cells (same training seeds, same episodes) and the paired differences with the ablation's bootstrap interval.
The rule: docs/results/decision_rules/decision_rule_pretraining.txt. Every step is a real CLI run; a finished one
is reused.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.ablation import SETTINGS, recipe_mismatch
from benchmarks.common import (
    REPO_ID, ROW_NAMES, TRAIN_SEED, VALIDATION_DATA, VALIDATION_DEMOS, VALIDATION_SEED, evaluate, paired_difference,
    record_demos, record_once, run, train_command, verdict,
)
from lerobot_peract3d.schema import CONDITIONS

PRETRAIN_CONFIG = "configs/pretrain_drawer.json"
FINETUNE_CONFIG = "configs/masked_reconstruction.json"
UNLABELED_REPO = "local/drawer_unlabeled"
PRETRAIN_SEED = 1000
SETTING = "three_demos"  # the ablation's setting the fine-tunes share (its demos, steps and baselines)
ROW = "pretrained + masked"
BASELINES = (ROW_NAMES["none"], ROW_NAMES["masked"])
TARGET_PCT = 80.0  # the target for the pretrained 3-demo row


def unlabeled_data(args: argparse.Namespace) -> Path:
    return Path(f"data/drawer_unlabeled_{args.placements}x{args.poses + 1}")


def record_unlabeled(args: argparse.Namespace) -> Path:
    """The pretraining frames: --placements placements of the training appearance, --poses arm poses each."""
    root = unlabeled_data(args)
    record_once(root, [sys.executable, "-m", "conversion.record", "--world", "drawer", "--unlabeled", "--poses",
                       str(args.poses), "--condition", "open_drawer", "--drawer", "random", "--repo-id", UNLABELED_REPO,
                       "--episodes", str(args.placements), "--seed", str(args.first_placement)],
                args.out / "record_unlabeled.log", threads=1)
    return root


def trained(train_dir: Path, steps: int, cmd: list[str]) -> tuple[Path, float | None]:
    """The last checkpoint of a training, run unless it finished (an unfinished one starts again)."""
    last = train_dir / "checkpoints" / f"{steps:06d}" / "pretrained_model"
    if last.is_dir():
        return last, None
    if train_dir.exists():
        print(f"{train_dir}: unfinished training, started again", flush=True)
        shutil.rmtree(train_dir)
    start = time.perf_counter()
    run(cmd, train_dir.with_suffix(".log"), threads=1)
    return last, time.perf_counter() - start


def quality(model: Path, out: Path, demos: int, data: Path | None = None) -> dict:
    """benchmarks.reconstruction_quality of a checkpoint on the first `demos` demos of `data` (default: our world's
    validation demos), reused once written."""
    path = out / "reconstruction_quality.json"
    if not path.is_file():
        run([sys.executable, "-m", "benchmarks.reconstruction_quality", str(model), "--demos", str(demos), "--json",
             str(path), *(["--data", str(data)] if data is not None else [])], out / "reconstruction_quality.log",
            threads=1)
    return json.loads(path.read_text())


def pretrain(args: argparse.Namespace, data: Path) -> dict:
    folder = args.out / "pretrain"
    model, seconds = trained(folder / "train", args.pretrain_steps,
                             train_command(PRETRAIN_CONFIG, data, folder / "train", args.pretrain_steps,
                                           repo_id=UNLABELED_REPO, seed=PRETRAIN_SEED))
    result_json = folder / "pretrain.json"
    done = json.loads(result_json.read_text()) if result_json.is_file() else {}
    result = {"model": str(model), "data": str(data), "steps": args.pretrain_steps, "seed": PRETRAIN_SEED,
              "train_seconds": seconds if seconds is not None else done.get("train_seconds"),
              "reconstruction_quality": quality(model, folder, args.quality_demos)}
    result_json.write_text(json.dumps(result, indent=2))
    return result


def finetune_cell(args: argparse.Namespace, pretrained: Path, seed: int) -> dict:
    """Fine-tune the pretrained checkpoint at one training seed, evaluate and score it (reused when done)."""
    folder = args.out / "finetune" / f"seed{seed}"
    result_json = folder / "cell.json"
    if result_json.is_file():
        return json.loads(result_json.read_text())
    setting = SETTINGS[SETTING]
    start = time.perf_counter()
    model, seconds = trained(folder / "train", setting.steps, train_command(
        FINETUNE_CONFIG, setting.data(), folder / "train", setting.steps, seed=seed,
        extra=[f"--policy.path={pretrained}", "--policy.objective=policy",
               f"--policy.scheduler_decay_steps={setting.steps}"]))
    saved = json.loads((model / "train_config.json").read_text())
    if saved["seed"] != seed or Path(saved["policy"]["pretrained_path"]) != pretrained:
        raise RuntimeError(f"{model} was not fine-tuned from {pretrained} at seed {seed}: remove its run")
    successes = {c: evaluate(model, c, args.episodes, folder / f"eval_{c}", seed=VALIDATION_SEED, seed_offset=0,
                             threads=1) for c in CONDITIONS}
    result = {"setting": SETTING, "row": ROW, "seed": seed, "steps": setting.steps, "pretrained": str(pretrained),
              "train_seconds": seconds, "cell_seconds": time.perf_counter() - start,
              "successes": {c: [bool(s) for s in ok] for c, ok in successes.items()},
              "reconstruction_quality": quality(model, folder, args.quality_demos)}
    result_json.write_text(json.dumps(result, indent=2))
    return result


def baseline_cells(ablation_report: Path, episodes: int) -> list[dict]:
    """The ablation's committed 3-demo PerAct and masked cells, cut to `episodes` per condition."""
    report = json.loads(ablation_report.read_text())
    if report["validation_seed"] != VALIDATION_SEED or report["settings"][SETTING] != json.loads(
            json.dumps(SETTINGS[SETTING].__dict__)):
        raise RuntimeError(f"{ablation_report} ran {SETTING} otherwise than benchmarks.ablation does now")
    cells = [{**c, "successes": {k: v[:episodes] for k, v in c["successes"].items()}}
             for c in report["cells"] if c["setting"] == SETTING and c["row"] in BASELINES]
    for c in cells:
        if other := recipe_mismatch(c, 1.0, []):
            raise RuntimeError(f"{ablation_report}'s {SETTING} / {c['row']} cell of seed {c['seed']} trained with "
                               f"{other}, not today's recipe: its baselines would not be the fine-tunes' recipe")
    return cells


def matrix(cells: list[dict], row: str, seeds: list[int]) -> np.ndarray:
    """(seeds, conditions x episodes) 0/1 successes of one row, in a fixed order (the pairing)."""
    by_seed = {c["seed"]: c for c in cells if c["row"] == row}
    return np.array([[s for cond in CONDITIONS for s in by_seed[seed]["successes"][cond]] for seed in seeds], float)


def summarize(finetuned: list[dict], baselines: list[dict], seeds_to_read: int) -> dict:
    rng = np.random.default_rng(0)
    cells = finetuned + baselines
    rows = {}
    for row in (ROW, *BASELINES):
        seeds = sorted(c["seed"] for c in cells if c["row"] == row)
        if seeds:
            pct = 100 * matrix(cells, row, seeds).mean(1)
            rows[row] = {"seeds": seeds, "success_pct": [float(x) for x in pct], "mean": float(pct.mean()),
                         "per_condition_pct": {c: float(np.mean([100 * np.mean(x["successes"][c]) for x in cells
                                                                 if x["row"] == row])) for c in CONDITIONS}}
    paired = {}
    mine = rows.get(ROW, {}).get("seeds", [])
    for base in BASELINES:
        common = sorted(set(mine) & set(rows.get(base, {}).get("seeds", [])))
        if common:
            paired[base] = {"seeds": common, **paired_difference(matrix(cells, ROW, common),
                                                                matrix(cells, base, common), rng)}
    if len(mine) < seeds_to_read:
        reading = {"status": "partial", "rows": {}}
    else:
        reading = {"status": "read", "rows": {b: verdict(p["ci95"]) for b, p in paired.items()}}
        reading["target_met"] = rows[ROW]["mean"] >= TARGET_PCT
    return {"rows": rows, "paired": paired, "reading": reading}


def markdown(report: dict) -> str:
    s, episodes = report["summary"], report["episodes_per_condition"]
    pre = report["pretraining"]
    lines = [f"Pretrained on {pre['data']} ({pre['steps']} steps, seed {pre['seed']}), fine-tuned on the ablation's "
             f"3-demo set; closed loop on the validation seeds {VALIDATION_SEED}-{VALIDATION_SEED + episodes - 1}, "
             f"{episodes} episodes per condition. Baselines: the ablation's committed 3-demo cells.", "",
             "| row | seed | " + " | ".join(CONDITIONS) + " | total | hidden IoU | visible IoU | hidden RGB err |",
             "|" + "---|" * (len(CONDITIONS) + 6)]
    for c in sorted(report["cells"], key=lambda c: ((ROW, *BASELINES).index(c["row"]), c["seed"])):
        q = c.get("reconstruction_quality") or {}
        iou = [f"{q[k]['occupancy_iou']:.2f}" if k in q else "-" for k in ("hidden", "visible")]
        rgb = f"{q['hidden']['rgb_error']:.3f}" if "hidden" in q else "-"
        total = sum(sum(v) for v in c["successes"].values())
        lines.append(f"| {c['row']} | {c['seed']} | " + " | ".join(str(sum(c["successes"][k])) for k in CONDITIONS)
                     + f" | {total}/{episodes * len(CONDITIONS)} | {iou[0]} | {iou[1]} | {rgb} |")
    q = pre.get("reconstruction_quality") or {}
    if "hidden" in q:
        lines += ["", f"The pretrained checkpoint itself on the validation demos: hidden-patch occupancy IoU "
                      f"{q['hidden']['occupancy_iou']:.2f}, visible {q['visible']['occupancy_iou']:.2f}; hidden RGB "
                      f"error {q['hidden']['rgb_error']:.3f}."]
    lines += [""]
    for row, v in s["rows"].items():
        lines.append(f"- {row}: mean {v['mean']:.1f}% over seeds {v['seeds']} (per seed "
                     f"{', '.join(f'{x:.1f}' for x in v['success_pct'])})")
    for base, p in s["paired"].items():
        lines.append(f"- {ROW} - {base}: {p['mean_points']:+.1f} points [{p['ci95'][0]:+.1f}, {p['ci95'][1]:+.1f}] "
                     f"over seeds {p['seeds']} (per seed {', '.join(f'{x:+.1f}' for x in p['per_seed_points'])})")
    read = s["reading"]
    if read["status"] == "partial":
        lines.append("- by the rule: partial (fewer than 3 fine-tuned seeds), nothing is read yet")
    else:
        lines += [f"- by the rule, against {b}: {v}" for b, v in read["rows"].items()]
        lines.append(f"- target (>= {TARGET_PCT:g}% averaged): {'met' if read['target_met'] else 'not met'}")
    return "\n".join(lines)


def write_report(args: argparse.Namespace) -> dict:
    finetuned = [json.loads(p.read_text()) for p in sorted((args.out / "finetune").glob("seed*/cell.json"))]
    baselines = baseline_cells(args.ablation_report, args.episodes)
    pre_json = args.out / "pretrain" / "pretrain.json"
    report = {"episodes_per_condition": args.episodes, "validation_seed": VALIDATION_SEED,
              "pretraining": json.loads(pre_json.read_text()) if pre_json.is_file() else {},
              "cells": finetuned + baselines, "summary": summarize(finetuned, baselines, args.seeds_to_read)}
    args.report.parent.mkdir(parents=True, exist_ok=True)
    args.report.with_suffix(".json").write_text(json.dumps(report, indent=2))
    args.report.with_suffix(".md").write_text(markdown(report) + "\n")
    return report


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.pretraining", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--placements", type=int, default=200, help="unlabeled placements to pretrain on")
    ap.add_argument("--poses", type=int, default=5, help="arm poses per placement (frames: one more)")
    ap.add_argument("--first-placement", type=int, default=20000, help="the first placement seed")
    ap.add_argument("--pretrain-steps", type=int, default=2500)
    ap.add_argument("--seeds", nargs="+", type=int, default=[1000, 1001, 1002], help="fine-tuning seeds")
    ap.add_argument("--seeds-to-read", type=int, default=3, help="fine-tuned seeds before the rule reads")
    ap.add_argument("--episodes", type=int, default=10, help="validation episodes per condition (seeds from 1000)")
    ap.add_argument("--quality-demos", type=int, default=10, help="validation demos the reconstruction is scored on")
    ap.add_argument("--ablation-report", type=Path, default=Path("docs/results/ablation.json"))
    ap.add_argument("--out", type=Path, default=Path("outputs/pretraining"))
    ap.add_argument("--report", type=Path, default=Path("outputs/pretraining/pretraining"),
                    help="path stem of the report (.json, .md)")
    ap.add_argument("--report-only", action="store_true", help="rewrite the report from what finished")
    args = ap.parse_args(argv)
    if args.report_only:
        print(markdown(write_report(args)))
        return 0
    if args.first_placement < VALIDATION_SEED + 2 * VALIDATION_DEMOS:
        ap.error(f"--first-placement must lie past the demo and validation seeds (>= "
                 f"{VALIDATION_SEED + 2 * VALIDATION_DEMOS})")
    baseline_cells(args.ablation_report, args.episodes)  # baselines of another recipe: refused before any training
    data = record_unlabeled(args)
    setting = SETTINGS[SETTING]
    record_demos(setting.data(), REPO_ID, TRAIN_SEED, setting.demos, "cycle", log=args.out / "record_3.log")
    record_demos(VALIDATION_DATA, "local/validation", VALIDATION_SEED, VALIDATION_DEMOS,
                 log=args.out / "record_validation.log")
    pretrained = Path(pretrain(args, data)["model"])
    for seed in args.seeds:
        cell = finetune_cell(args, pretrained, seed)
        print(f"fine-tune seed {seed}: {sum(sum(v) for v in cell['successes'].values())}/"
              f"{args.episodes * len(CONDITIONS)}", flush=True)
        write_report(args)
    print(markdown(write_report(args)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
