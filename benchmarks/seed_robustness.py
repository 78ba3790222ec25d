"""Seed robustness of the recipe (docs/results/decision_rules/decision_rule_seed_robustness.txt): where each training
seed's episodes fail, and the tail average of its checkpoints against its last checkpoint, closed loop on the
validation seeds.

    python -m benchmarks.ablation --settings recipe --rows "w/ Masked Reconstruction" --seeds 1000 1001 1002 \\
        --save-freq 250 --out outputs/seed_robustness --reuse none       # the baseline cells, 250-step checkpoints
    python -m benchmarks.seed_robustness --out outputs/seed_robustness    # analysis, candidate, report

A candidate recipe (docs/results/decision_rules/decision_rule_recolor.txt) trains with `benchmarks.ablation
--train-arg ...` into its own --out, and `--baseline outputs/seed_robustness` compares its tail averages with the
recipe's instead of with its own last checkpoints.

Per training seed whose training has finished, each step reused when done, one thread each, `--jobs` at once:
1. `lerobot_peract3d.checkpoint_average` of the rule's steps, then `lerobot-eval` of it on every condition (and of
   each tail checkpoint alone with `--single-checkpoints`).
2. Then `benchmarks.keyframe_errors` of the last checkpoint on the analysis conditions, the validation seeds the
   cells are evaluated on (from 1000, seed offset 0): each keyframe's error against the expert's from the same start.
The report (`--report` .json / .md) is written from what has finished: the committed ablation cells, this run's
cells and averages per seed and condition, the paired difference (average - last checkpoint, or average - the
baseline run's average) with the ablation's bootstrap interval, the rule's reading and the issue's targets, and the
failure analysis.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from benchmarks.ablation import Cell
from benchmarks.common import VALIDATION_SEED, eval_successes, evaluate, paired_difference, run, verdict
from lerobot_peract3d.checkpoint_average import average, default_out
from lerobot_peract3d.schema import CONDITIONS, EXPERT_KEYFRAME_NAMES

ROW = "w/ Masked Reconstruction"
SETTING = "recipe"
# the rule's candidate and analysis, written before their results
AVERAGE_STEPS = (1500, 1750, 2000, 2250, 2500)
SINGLE_STEPS = AVERAGE_STEPS[:-1]  # the amendment: each tail checkpoint alone (the last is the baseline's)
ANALYSIS_CONDITIONS = ("open_drawer", "random_color_frames", "random_color_full_body", "random_texture_frame",
                       "small_body")
FRAME_CONDITIONS = ("random_color_frames", "random_color_full_body", "random_texture_frame")  # the frame's looks
CONDITION_TARGET = 8  # of 10, every condition on every seed
AVERAGE_TARGET_PCT = 90.0
COMMITTED = Path("docs/results/ablation.json")
KEYFRAMES = EXPERT_KEYFRAME_NAMES[:2]  # the keyframes the analysis reports: pregrasp, grasp
GRASP_ERROR_BINS = ((3.0, "< 3"), (10.0, "3-10"), (float("inf"), ">= 10"))


def evaluate_seed(out: Path, seed: int, episodes: int, slots: threading.Semaphore, singles: bool = False) -> None:
    """The candidate of one training seed whose training has finished; with `singles`, the tail checkpoints alone
    too."""
    folder = Cell(SETTING, ROW, seed).folder(out)
    run_dir = folder / "train"
    model = default_out(run_dir, list(AVERAGE_STEPS))
    if not model.is_dir():
        average(run_dir, list(AVERAGE_STEPS))
    for c in CONDITIONS:
        evaluate(model, c, episodes, folder / "tail_average" / f"eval_{c}", seed=VALIDATION_SEED, seed_offset=0,
                 threads=1, slots=slots)
    for step in SINGLE_STEPS if singles else ():
        for c in CONDITIONS:
            evaluate(run_dir / "checkpoints" / f"{step:06d}" / "pretrained_model", c, episodes,
                     folder / f"checkpoint_{step:06d}" / f"eval_{c}", seed=VALIDATION_SEED, seed_offset=0, threads=1,
                     slots=slots)


def analyse_seed(out: Path, seed: int, episodes: int, slots: threading.Semaphore) -> None:
    """The failure analysis of one training seed's last checkpoint."""
    folder = Cell(SETTING, ROW, seed).folder(out)
    last = folder / "train" / "checkpoints" / f"{AVERAGE_STEPS[-1]:06d}" / "pretrained_model"
    errors = folder / "keyframe_errors.json"
    if not errors.is_file():
        run([sys.executable, "-m", "benchmarks.keyframe_errors", "--checkpoint", str(last), "--episodes",
             str(episodes), "--conditions", *ANALYSIS_CONDITIONS, "--seed", str(VALIDATION_SEED), "--seed-offset", "0",
             "--out", str(errors)], folder / "keyframe_errors.log", threads=1, slots=slots)


def evaluated(folder: Path, episodes: int) -> dict | None:
    """Per condition successes of the lerobot-eval runs under `folder` (eval_<condition>), None until all ran."""
    if not all((folder / f"eval_{c}" / "eval_info.json").is_file() for c in CONDITIONS):
        return None
    return {c: eval_successes(folder / f"eval_{c}")[:episodes] for c in CONDITIONS}


def collected(out: Path, seeds: list[int], episodes: int) -> dict:
    """Per seed what has finished: the baseline cell, the average's successes, the keyframe errors."""
    per_seed = {}
    for seed in seeds:
        folder = Cell(SETTING, ROW, seed).folder(out)
        entry = {}
        if (folder / "cell.json").is_file():
            entry["baseline"] = json.loads((folder / "cell.json").read_text())["successes"]
        if (ok := evaluated(folder / "tail_average", episodes)) is not None:
            entry["tail_average"] = ok
        singles = {step: ok for step in SINGLE_STEPS
                   if (ok := evaluated(folder / f"checkpoint_{step:06d}", episodes)) is not None}
        if singles:
            entry["checkpoints"] = singles
        if (folder / "keyframe_errors.json").is_file():
            entry["keyframe_errors"] = json.loads((folder / "keyframe_errors.json").read_text())
        per_seed[seed] = entry
    return per_seed


def committed_cells(seeds: list[int]) -> dict:
    """The ablation's committed recipe cells of the row (trained on another machine), by seed."""
    if not COMMITTED.is_file():
        return {}
    cells = json.loads(COMMITTED.read_text())["cells"]
    return {c["seed"]: c["successes"] for c in cells if c["setting"] == SETTING and c["row"] == ROW
            and c["seed"] in seeds}


def targets(by_seed: dict[int, dict], committed: dict[int, dict]) -> dict:
    """The issue's targets for one set of per-seed successes (all seeds present)."""
    per_condition = {c: [sum(s[c]) for s in by_seed.values()] for c in CONDITIONS}
    mean_pct = float(np.mean([100 * np.mean([x for c in CONDITIONS for x in s[c]]) for s in by_seed.values()]))
    committed_mean = {c: float(np.mean([sum(s[c]) for s in committed.values()])) for c in CONDITIONS} if committed else {}
    lower = [c for c in committed_mean if np.mean(per_condition[c]) < committed_mean[c]]
    return {"every_condition_at_least_8": all(min(v) >= CONDITION_TARGET for v in per_condition.values()),
            "below_8": {c: v for c, v in per_condition.items() if min(v) < CONDITION_TARGET},
            "mean_pct": mean_pct, "mean_at_least_90": mean_pct >= AVERAGE_TARGET_PCT,
            "conditions_lower_than_committed": lower}


def step_medians(episodes: list[dict], k: int) -> dict | None:
    """Median position (cm) and rotation (deg) error of the policy's k-th keyframe against the expert's."""
    steps = [e["steps"][k] for e in episodes if len(e["steps"]) > k]
    if not steps:
        return None
    return {"position_cm": float(np.median([s["position_cm"] for s in steps])),
            "rotation_deg": float(np.median([s["rotation_deg"] for s in steps]))}


def error_bin(episode: dict) -> str:
    """How far the grasp keyframe was from the expert's: a near miss or another place altogether."""
    if len(episode["steps"]) < 2:
        return "no grasp"
    cm = episode["steps"][1]["position_cm"]
    return next(name for limit, name in GRASP_ERROR_BINS if cm < limit)


def grasp_heights(failed: list[tuple[int, dict]]) -> list[float] | None:
    """Signed height errors (cm, up > 0) of the failed episodes' grasp keyframes, sorted; None where the analysis
    predates the signed error."""
    steps = [e["steps"][1] for _, e in failed if len(e["steps"]) > 1]
    if not steps or any("height_cm" not in s for s in steps):
        return None
    return sorted(round(s["height_cm"], 1) for s in steps)


def failure_analysis(per_seed: dict) -> dict:
    """Per analysis condition, pooled over the seeds: failed episodes, the pre-grasp and grasp errors of failed and
    of successful episodes, how far off the failed grasps were, the failures per target drawer, and whether
    keyframe_errors' successes match lerobot-eval's. (keyframe_errors' own "first step off tolerance" is kept in
    the JSON; its 2 cm flags most successful pre-grasps too, so it does not tell failures apart.)"""
    out = {}
    for c in ANALYSIS_CONDITIONS:
        episodes = [(seed, e) for seed, s in per_seed.items() if "keyframe_errors" in s
                    for e in s["keyframe_errors"].get(c, [])]
        if not episodes:
            continue
        failed = [(seed, e) for seed, e in episodes if not e["success"]]
        succeeded = [e for _, e in episodes if e["success"]]
        drawers = Counter(e["drawer"] for _, e in episodes)
        failed_drawers = Counter(e["drawer"] for _, e in failed)
        agree = [e["success"] == s["baseline"][c][i] for seed, s in per_seed.items()
                 if "baseline" in s and "keyframe_errors" in s
                 for i, e in enumerate(s["keyframe_errors"].get(c, []))]
        out[c] = {"episodes": len(episodes), "failed": len(failed),
                  "failed_per_seed": {str(seed): sum(1 for s2, _ in failed if s2 == seed) for seed, s in per_seed.items()
                                      if c in s.get("keyframe_errors", {})},
                  "first_step_off_tolerance": dict(Counter(e["failure"] for _, e in failed).most_common()),
                  "median_error": {name: {"failed": step_medians([e for _, e in failed], k),
                                          "succeeded": step_medians(succeeded, k)}
                                   for k, name in enumerate(KEYFRAMES)},
                  "failed_by_grasp_error_cm": dict(Counter(error_bin(e) for _, e in failed)),
                  "failed_grasp_height_cm": grasp_heights(failed),
                  "failed_per_drawer": {d: f"{failed_drawers.get(d, 0)}/{n}" for d, n in sorted(drawers.items())},
                  "matches_lerobot_eval": f"{sum(agree)}/{len(agree)}" if agree else None}
    return out


def checkpoint_spread(per_seed: dict) -> dict:
    """Totals of each evaluated tail checkpoint per seed (the last is the baseline's); the range within each seed
    whose every checkpoint was evaluated, and the range between seeds at each step every seed has."""
    def total(ok: dict) -> int:
        return sum(sum(v) for v in ok.values())

    totals = {s: {**{step: total(ok) for step, ok in e.get("checkpoints", {}).items()},
                  AVERAGE_STEPS[-1]: total(e["baseline"])}
              for s, e in per_seed.items() if "baseline" in e and e.get("checkpoints")}
    if not totals:
        return {}
    steps = [st for st in AVERAGE_STEPS if len(totals) == len(per_seed) and all(st in t for t in totals.values())]
    return {"totals": {str(s): {str(k): v for k, v in sorted(t.items())} for s, t in totals.items()},
            "within_seed_range": {str(s): max(t.values()) - min(t.values()) for s, t in totals.items()
                                  if len(t) == len(AVERAGE_STEPS)},
            "between_seeds_range": {str(st): max(t[st] for t in totals.values()) - min(t[st] for t in totals.values())
                                    for st in steps}}


def train_args(out: Path, seeds: list[int]) -> list[str]:
    """The policy overrides this run's cells trained with (benchmarks.ablation --train-arg; [] for the defaults)."""
    found = {tuple(json.loads(p.read_text()).get("train_args", [])) for s in seeds
             if (p := Cell(SETTING, ROW, s).folder(out) / "cell.json").is_file()}
    if len(found) > 1:
        raise RuntimeError(f"{out} holds cells trained with different --train-arg: {sorted(found)}")
    return list(found.pop()) if found else []


def summarize(per_seed: dict, committed: dict, episodes: int, reference: dict | None = None) -> dict:
    """The reading of the tail average against this run's last checkpoints, or against `reference` (by seed, the
    baseline run's tail averages) for a candidate recipe."""
    seeds = sorted(per_seed)
    against_baseline_run = reference is not None
    if reference is None:
        reference = {s: per_seed[s]["baseline"] for s in seeds if "baseline" in per_seed[s]}
    done = [s for s in seeds if "tail_average" in per_seed[s] and s in reference]
    summary = {"seeds": seeds, "paired_seeds": done, "episodes_per_condition": episodes,
               "average_steps": list(AVERAGE_STEPS), "failure_analysis": failure_analysis(per_seed),
               "checkpoint_spread": checkpoint_spread(per_seed)}
    if committed and len(committed) == len(seeds):
        summary["committed_targets"] = targets(committed, committed)
    last = {s: per_seed[s]["baseline"] for s in seeds if "baseline" in per_seed[s]}
    if len(last) == len(seeds):
        summary["baseline_targets"] = targets(last, committed)
    if len(done) < len(seeds):
        summary["reading"] = "partial"
        return summary
    baseline = {s: reference[s] for s in seeds}
    candidate = {s: per_seed[s]["tail_average"] for s in seeds}
    summary["tail_average_targets"] = targets(candidate, committed)

    def as_matrix(d: dict, conditions=CONDITIONS) -> np.ndarray:
        return np.array([[x for c in conditions for x in d[s][c]] for s in seeds], dtype=float)

    matrix = {"baseline": as_matrix(baseline), "tail_average": as_matrix(candidate)}
    diff = paired_difference(matrix["tail_average"], matrix["baseline"], np.random.default_rng(0))
    if against_baseline_run:
        summary["frame_conditions_paired"] = paired_difference(
            as_matrix(candidate, FRAME_CONDITIONS), as_matrix(baseline, FRAME_CONDITIONS), np.random.default_rng(0))
    totals = {name: [int(m[i].sum()) for i in range(len(seeds))] for name, m in matrix.items()}
    read = verdict(diff["ci95"])
    adopted = read == "helps" or (read != "hurts" and min(totals["tail_average"]) > min(totals["baseline"])
                                  and sum(totals["tail_average"]) >= sum(totals["baseline"]))
    summary.update({"paired": diff, "totals": totals, "reading": read, "adopted": bool(adopted)})
    return summary


def markdown(per_seed: dict, committed: dict, summary: dict, episodes: int, reference: dict | None = None,
             candidate: list[str] = ()) -> str:
    """The report; with `reference` (the baseline run's tail averages) this run is the candidate trained with the
    policy overrides `candidate`."""
    which = f"candidate ({' '.join(candidate)}) " if reference is not None else ""
    lines = [f"Closed loop on the validation seeds {VALIDATION_SEED}-{VALIDATION_SEED + episodes - 1} "
             f"(`--env.seed_offset=0`), {episodes} episodes per condition; successes per seed. Row: {ROW}, the "
             f"recipe's 10 demos. Tail average: the mean of the weights at steps {', '.join(map(str, AVERAGE_STEPS))}.",
             "", "| policy | seed | " + " | ".join(CONDITIONS) + " | total |", "|" + "---|" * (len(CONDITIONS) + 3)]
    sources = [("committed last checkpoint (another machine)", committed)]
    if reference is not None:
        sources.append(("recipe, tail average (baseline)", reference))
    sources += [(which + name, {s: v[key] for s, v in per_seed.items() if key in v})
                for name, key in (("last checkpoint (this machine)", "baseline"), ("tail average", "tail_average"))]
    for name, by_seed in sources:
        for seed in sorted(by_seed):
            ok = by_seed[seed]
            lines.append(f"| {name} | {seed} | " + " | ".join(str(sum(ok[c])) for c in CONDITIONS)
                         + f" | {sum(sum(ok[c]) for c in CONDITIONS)}/{episodes * len(CONDITIONS)} |")
    lines.append("")
    if summary["reading"] == "partial":
        lines.append(f"By the rule: partial ({len(summary['paired_seeds'])} of {len(summary['seeds'])} seeds paired), "
                     "nothing is read yet.")
    else:
        p = summary["paired"]
        compared = ("Candidate's tail average - the recipe's tail average" if reference is not None
                    else "Tail average - last checkpoint")
        lines += [f"{compared}: {p['mean_points']:+.1f} points [{p['ci95'][0]:+.1f}, "
                  f"{p['ci95'][1]:+.1f}] over {len(summary['seeds'])} seeds (per seed "
                  f"{', '.join(f'{x:+.1f}' for x in p['per_seed_points'])}); totals per seed "
                  f"{summary['totals']['baseline']} -> {summary['totals']['tail_average']}."]
        if "frame_conditions_paired" in summary:
            f = summary["frame_conditions_paired"]
            lines.append(f"The same over the frame's appearance conditions ({', '.join(FRAME_CONDITIONS)}; "
                         f"descriptive): {f['mean_points']:+.1f} points [{f['ci95'][0]:+.1f}, {f['ci95'][1]:+.1f}].")
        lines.append(f"By the rule: {summary['reading']}; {'adopted' if summary['adopted'] else 'not adopted'}.")
    lines += ["", "The issue's targets (every condition >= 8/10 on every seed; mean >= 90 %; no condition's mean lower "
              "than the committed cells'):", ""]
    for key, name in (("committed_targets", "committed cells"),
                      ("baseline_targets", which + "last checkpoint, this machine"),
                      ("tail_average_targets", which + "tail average")):
        if key in summary:
            t = summary[key]
            below = "; ".join(f"{c} {v}" for c, v in t["below_8"].items()) or "none"
            lower = ", ".join(t["conditions_lower_than_committed"]) or "none"
            lines.append(f"- {name}: mean {t['mean_pct']:.1f} %; conditions below 8/10 on some seed: {below}; "
                         f"conditions whose mean is lower than the committed cells': {lower}")
    spread = summary["checkpoint_spread"]
    if spread:
        lines += ["", "Each tail checkpoint alone (successes of 60; the amendment's descriptive measure):", "",
                  "| seed | " + " | ".join(f"step {s}" for s in AVERAGE_STEPS) + " | range within the seed |",
                  "|" + "---|" * (len(AVERAGE_STEPS) + 2)]
        for seed, t in spread["totals"].items():
            lines.append(f"| {seed} | " + " | ".join(str(t.get(str(s), "not run")) for s in AVERAGE_STEPS)
                         + f" | {spread['within_seed_range'].get(seed, '-')} |")
        lines.append("| range between seeds | " + " | ".join(str(spread["between_seeds_range"].get(str(s), "-"))
                                                          for s in AVERAGE_STEPS) + " | |")
    fa = summary["failure_analysis"]
    if fa:
        lines += ["", "Failure analysis of the last checkpoints (`benchmarks.keyframe_errors`, the same episodes): "
                  "the policy's keyframes against the expert's from the same start, median errors of the failed and "
                  "of the successful episodes, pooled over the seeds.", "",
                  "| condition | failed | per seed | pre-grasp error, failed / succeeded | grasp error, failed / "
                  "succeeded | failed grasps by error (cm) | failed grasps' height error (cm, up > 0) | failed per "
                  "target drawer | successes match lerobot-eval |",
                  "|---|---|---|---|---|---|---|---|---|"]

        def err(m: dict | None) -> str:
            return f"{m['position_cm']:.1f} cm {m['rotation_deg']:.0f} deg" if m else "-"

        for c, a in fa.items():
            errors = [" / ".join(err(a["median_error"][k][o]) for o in ("failed", "succeeded")) for k in KEYFRAMES]
            bins = ", ".join(f"{name}: {a['failed_by_grasp_error_cm'][name]}" for _, name in GRASP_ERROR_BINS
                             if name in a["failed_by_grasp_error_cm"]) or "-"
            drawers = ", ".join(f"{d} {v}" for d, v in a["failed_per_drawer"].items())
            heights = a.get("failed_grasp_height_cm")
            heights = ", ".join(f"{h:+.1f}" for h in heights) if heights else "-"
            lines.append(f"| {c} | {a['failed']}/{a['episodes']} | " + " / ".join(map(str, a["failed_per_seed"].values()))
                         + f" | {errors[0]} | {errors[1]} | {bins} | {heights} | {drawers} | "
                         f"{a['matches_lerobot_eval'] or '-'} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.seed_robustness", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("outputs/seed_robustness"), help="the ablation run's --out")
    ap.add_argument("--seeds", nargs="+", type=int, default=[1000, 1001, 1002], help="training seeds")
    ap.add_argument("--episodes", type=int, default=10, help="validation episodes per condition (seeds from 1000)")
    ap.add_argument("--jobs", type=int, default=1, help="steps at once, one thread each")
    ap.add_argument("--report", type=Path, default=Path("outputs/seed_robustness/seed_robustness"),
                    help="path stem of the report (.json, .md)")
    ap.add_argument("--baseline", type=Path, default=None,
                    help="the recipe's run (its --out): this run is a candidate, its tail averages paired with that "
                         "run's")
    ap.add_argument("--report-only", action="store_true", help="rewrite the report from what has finished")
    ap.add_argument("--single-checkpoints", action="store_true",
                    help="evaluate each tail checkpoint alone too (the rule's amendment)")
    args = ap.parse_args(argv)
    if args.baseline is not None and args.baseline.resolve() == args.out.resolve():
        ap.error(f"--baseline {args.baseline} is --out: a run paired with itself reads nothing")
    if not args.report_only:
        ready = [s for s in args.seeds if (Cell(SETTING, ROW, s).folder(args.out) / "train" / "checkpoints"
                                            / f"{AVERAGE_STEPS[-1]:06d}").is_dir()]
        print(f"trainings finished for seeds {ready} of {args.seeds}", flush=True)
        slots = threading.Semaphore(args.jobs)
        with ThreadPoolExecutor(args.jobs) as pool:  # every evaluation first, then the analysis
            for f in [pool.submit(evaluate_seed, args.out, s, args.episodes, slots, args.single_checkpoints)
                      for s in ready]:
                f.result()
            for f in [pool.submit(analyse_seed, args.out, s, args.episodes, slots) for s in ready]:
                f.result()
    per_seed = collected(args.out, args.seeds, args.episodes)
    committed = committed_cells(args.seeds)
    reference = None
    if args.baseline is not None:
        reference = {s: e["tail_average"] for s, e in collected(args.baseline, args.seeds, args.episodes).items()
                     if "tail_average" in e}
    candidate = train_args(args.out, args.seeds)
    summary = summarize(per_seed, committed, args.episodes, reference)
    args.report.parent.mkdir(parents=True, exist_ok=True)
    extra = {} if reference is None else {"train_args": candidate, "baseline_run": str(args.baseline),
                                          "baseline_tail_average": {str(s): v for s, v in reference.items()}}
    args.report.with_suffix(".json").write_text(json.dumps(
        {"row": ROW, "setting": SETTING, "validation_seed": VALIDATION_SEED, "committed": committed, **extra,
         "per_seed": {str(s): {k: v for k, v in e.items() if k != "keyframe_errors"} for s, e in per_seed.items()},
         "summary": summary}, indent=2))
    text = markdown(per_seed, committed, summary, args.episodes, reference, candidate)
    args.report.with_suffix(".md").write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
