"""Issue 35's LIBERO setting: pretrain the masked reconstruction on unlabeled frames of LIBERO-90's scenes, then
fine-tune one multi-task LIBERO-Goal policy on 1 and on 5 demos a task, against the same policy from scratch.

    python -m benchmarks.pretraining_libero                 # record, pretrain, the grid (resumes finished steps)
    python -m benchmarks.pretraining_libero --demos 1 --jobs 2
    python -m benchmarks.pretraining_libero --report-only   # the report of what finished

1. records `--placements` fresh placements of every LIBERO-90 task on the LIBERO-Goal rig, `--poses` sampled arm
   poses each (`conversion.record --world libero --suite libero_90 --unlabeled --task all`: no expert, no action),
   unless the dataset is there; and one demo a LIBERO-Goal task at validation placements (seeds from 1000), the
   held-out frames the reconstruction is scored on;
2. pretrains once: `lerobot-train --config_path=configs/pretrain_libero.json` (objective "pretrain"), seed 1000;
3. per demo count (`--demos`), runs `benchmarks.libero` with the rows pretrained (fine-tuned from 2), masked and
   PerAct (both from scratch), at each training seed, `--steps` steps, evaluated on LIBERO's fixed initial states
   0..`--episodes`-1 of every task;
4. reports (`--report` .json / .md) each cell, the paired differences pretrained - masked and pretrained - PerAct
   per demo count, and the reading of the rule (docs/results/decision_rules/decision_rule_pretraining_libero.txt).
Every step is a real CLI run; a finished one is reused.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from benchmarks import libero
from benchmarks.common import record_once, train_command, verdict
from benchmarks.pretraining import quality, trained

PRETRAIN_CONFIG = "configs/pretrain_libero.json"
UNLABELED_SUITE = "libero_90"
UNLABELED_REPO = "local/libero_90_unlabeled"
HELD_OUT_REPO = "local/libero_goal_validation"
PRETRAIN_SEED = 1000
ROWS = ("pretrained", "masked", "PerAct")
BASELINES = ("masked", "PerAct")
TARGET_DEMOS = 1  # the target: a detectable gain at 1 demo a task, read against the masked row


def unlabeled_data(args: argparse.Namespace) -> Path:
    return Path(f"data/libero_90_unlabeled_{args.placements}x{args.poses + 1}")


def held_out_data() -> Path:
    return Path(f"data/libero_goal_validation_1demos_{libero.VALIDATION_SEED}")


def record_frames(args: argparse.Namespace) -> dict:
    """The pretraining frames and the held-out LIBERO-Goal demos, unless recorded; the seconds each took."""
    seconds = {}
    for root, cmd, log in [
        (unlabeled_data(args), ["--suite", UNLABELED_SUITE, "--unlabeled", "--task", "all", "--poses", str(args.poses),
                                "--episodes", str(args.placements), "--seed", "0", "--repo-id", UNLABELED_REPO],
         "record_unlabeled.log"),
        (held_out_data(), ["--suite", libero.SUITE, "--task", "all", "--episodes", "1", "--seed",
                           str(libero.VALIDATION_SEED), "--frames", "keyframes", "--every", "10", "--repo-id",
                           HELD_OUT_REPO], "record_held_out.log")]:
        start = time.perf_counter()
        if record_once(root, [sys.executable, "-m", "conversion.record", "--world", "libero", *cmd], args.out / log,
                       threads=1):
            seconds[root.name] = time.perf_counter() - start
    return seconds


def pretrain(args: argparse.Namespace) -> dict:
    """The one pretraining (reused when finished), its time and its reconstruction of the held-out frames."""
    folder = args.out / "pretrain"
    model, seconds = trained(folder / "train", args.pretrain_steps, train_command(
        PRETRAIN_CONFIG, unlabeled_data(args), folder / "train", args.pretrain_steps, repo_id=UNLABELED_REPO,
        seed=PRETRAIN_SEED, policy_args=[f"scheduler_decay_steps={args.pretrain_steps}"]))
    result_json = folder / "pretrain.json"
    done = json.loads(result_json.read_text()) if result_json.is_file() else {}
    result = {"model": str(model), "data": str(unlabeled_data(args)), "steps": args.pretrain_steps,
              "seed": PRETRAIN_SEED, "train_seconds": seconds if seconds is not None else done.get("train_seconds"),
              "reconstruction_quality": quality(model, folder, len(libero_tasks()), data=held_out_data())}
    result_json.write_text(json.dumps(result, indent=2))
    return result


def libero_tasks() -> list[str]:
    from lerobot_peract3d.sim.libero.env_config import suite_tasks

    return suite_tasks(libero.SUITE)


def grid_args(args: argparse.Namespace, demos: int, pretrained: Path | None, report_only: bool) -> list[str]:
    """benchmarks.libero's command line for one demo count of the grid."""
    argv = ["--demos", str(demos), "--steps", str(args.steps), "--episodes", str(args.episodes),
            "--seeds", *map(str, args.seeds), "--jobs", str(args.jobs), "--out", str(args.out / "grid"),
            "--report", str(grid_report(args, demos)), "--rows", *ROWS,
            "--pretrained", str(pretrained or args.out / "pretrain" / "train" / "checkpoints" /
                                f"{args.pretrain_steps:06d}" / "pretrained_model")]
    return argv + (["--report-only"] if report_only else [])


def grid_report(args: argparse.Namespace, demos: int) -> Path:
    """One demo count's benchmarks.libero report (its cells, per task), beside this one's."""
    return args.report.with_name(f"{args.report.name}_{demos}demos")


def reading(args: argparse.Namespace) -> dict:
    """Per demo count: the paired differences of the pretrained row and what the rule reads from them."""
    out = {}
    for demos in args.demos:
        path = grid_report(args, demos).with_suffix(".json")
        if not path.is_file():
            continue
        report = json.loads(path.read_text())
        seeds = {row: sorted(int(s) for s in entry["seeds"]) for row, by_step in report["summary"]["rows"].items()
                 for entry in by_step.values()}
        complete = all(seeds.get(row) == sorted(args.seeds) for row in ROWS)
        paired = report["summary"].get("paired_rows", {})
        verdicts = {}
        for base in BASELINES:
            p = paired.get(f"pretrained - {base}")
            if p is None:
                continue
            verdicts[base] = {"mean_points": p["all"]["mean_points"], "ci95": p["all"]["ci95"], "seeds": p["seeds"],
                              "reading": verdict(p["all"]["ci95"]) if complete else "partial"}
        rows = {row: by_step[str(args.steps)]["mean_pct"] for row, by_step in report["summary"]["rows"].items()
                if str(args.steps) in by_step}
        out[str(demos)] = {"complete": complete, "seeds": seeds, "mean_pct": rows, "pretrained_minus": verdicts}
    target = out.get(str(TARGET_DEMOS), {}).get("pretrained_minus", {}).get("masked", {})
    return {"demos": out, "target_met": None if target.get("reading", "partial") == "partial"
            else target["reading"] == "helps"}


def markdown(report: dict) -> str:
    pre = report.get("pretraining") or {}
    lines = ["# Pretraining on LIBERO-90's unlabeled frames, then 1 and 5 demos a LIBERO-Goal task", "",
             f"Pretrained on {pre.get('data', '-')} ({pre.get('steps', '-')} steps, seed {pre.get('seed', '-')}); each "
             f"row trained {report['steps']} steps at seeds {report['seeds']}, evaluated on LIBERO's fixed initial "
             f"states 0-{report['episodes'] - 1} of every task. Each demo count's cells, per task: its report beside "
             f"this one (`_<N>demos`).", "", "| demos a task | pretrained | masked | PerAct | pretrained - masked | pretrained - PerAct |",
             "|---|---|---|---|---|---|"]
    for demos, r in report["reading"]["demos"].items():
        pct = [f"{r['mean_pct'][row]:.1f} %" if row in r["mean_pct"] else "-" for row in ROWS]
        diffs = []
        for base in BASELINES:
            v = r["pretrained_minus"].get(base)
            diffs.append("-" if v is None else f"{v['mean_points']:+.1f} [{v['ci95'][0]:+.1f}, {v['ci95'][1]:+.1f}] "
                         f"({v['reading']})")
        lines.append(f"| {demos} | " + " | ".join(pct + diffs) + " |")
    q = pre.get("reconstruction_quality") or {}
    if "hidden" in q:
        lines += ["", f"The pretrained checkpoint on held-out LIBERO-Goal frames (one demo a task, placement seeds "
                      f"from {libero.VALIDATION_SEED}): hidden-patch occupancy IoU {q['hidden']['occupancy_iou']:.2f}, "
                      f"visible {q['visible']['occupancy_iou']:.2f}; hidden RGB error {q['hidden']['rgb_error']:.3f}."]
    met = report["reading"]["target_met"]
    lines += ["", f"Target (a detectable gain over the masked row at {TARGET_DEMOS} demo a task): "
                  f"{'partial, not read yet' if met is None else 'met' if met else 'not met'}."]
    return "\n".join(lines)


def write_report(args: argparse.Namespace, record_seconds: dict) -> dict:
    pre_json = args.out / "pretrain" / "pretrain.json"
    report = {"steps": args.steps, "seeds": args.seeds, "episodes": args.episodes, "record_seconds": record_seconds,
              "pretraining": json.loads(pre_json.read_text()) if pre_json.is_file() else {},
              "reading": reading(args)}
    args.report.parent.mkdir(parents=True, exist_ok=True)
    args.report.with_suffix(".json").write_text(json.dumps(report, indent=2))
    args.report.with_suffix(".md").write_text(markdown(report) + "\n")
    return report


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.pretraining_libero", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--placements", type=int, default=3, help="unlabeled placements a LIBERO-90 task")
    ap.add_argument("--poses", type=int, default=5, help="arm poses a placement (frames: one more)")
    ap.add_argument("--pretrain-steps", type=int, default=3000)
    ap.add_argument("--demos", nargs="+", type=int, default=[1, 5], help="demo counts a task to fine-tune on")
    ap.add_argument("--steps", type=int, default=1500, help="training steps of every row")
    ap.add_argument("--seeds", nargs="+", type=int, default=[1000, 1001, 1002], help="training seeds")
    ap.add_argument("--episodes", type=int, default=10, help="fixed initial states a task (from 0)")
    ap.add_argument("--jobs", type=int, default=2, help="steps at once, one thread each")
    ap.add_argument("--out", type=Path, default=Path("outputs/pretraining_libero"))
    ap.add_argument("--report", type=Path, default=Path("docs/results/pretraining_libero"),
                    help="path stem of the report (.json, .md)")
    ap.add_argument("--report-only", action="store_true", help="rewrite the reports from what finished")
    return ap.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.report_only:
        for demos in args.demos:
            libero.main(grid_args(args, demos, None, report_only=True))
        print(markdown(write_report(args, {})))
        return 0
    args.out.mkdir(parents=True, exist_ok=True)
    record_seconds = record_frames(args)
    pretrained = Path(pretrain(args)["model"])
    for demos in args.demos:
        libero.main(grid_args(args, demos, pretrained, report_only=False))
        write_report(args, record_seconds)
    print(markdown(write_report(args, record_seconds)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
