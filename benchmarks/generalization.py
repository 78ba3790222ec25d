"""Does the policy generalize to new cabinet poses? An offline measurement, no closed-loop evaluation.

    python -m benchmarks.generalization                      # the recipe
    python -m benchmarks.generalization --variant wide='{"local_channels": 32}' --variants recipe wide

1. records, unless they are there, the 10 training demos (seeds 0-9, table1's dataset) and 20 validation demos
   (seeds from 1000: neither training seeds nor the evaluation seeds, which start at 100000);
2. trains one policy per variant (a set of policy fields over the recipe) on the training demos with a Table I config's recipe (augmentation, masking,
   lr schedule), each in its own process on one thread (both run at once on a 2-core machine);
3. every `--eval-every` steps scores the keyframe rows of both sets, i.e. the observations evaluation sees (the
   first frame and the settled arm at each keyframe), against the next keyframe: translation error (cm),
   rotation error (deg, up to the gripper's half-turn symmetry), gripper accuracy, and the distance of each
   predicted position to the nearest *training* target of the same task (instruction) and keyframe step. A
   policy that memorizes lands near training targets (small distance) far from the validation targets (large error).
Prints the learning curves and the final per-keyframe table of every variant, side by side; writes JSON.

    python -m benchmarks.generalization --checkpoint <pretrained_model> --train-data <root> --validation-data <root>

scores one saved policy on any world's recorded demos (a LIBERO policy on demos of validation placements), with a
per-task summary for a multi-task set.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.common import (
    TRAIN_DATA, VALIDATION_DATA, VALIDATION_DEMOS, VALIDATION_SEED, keyframe_rows, load_policy, load_rows,
    record_demos,
)
from lerobot_peract3d.schema import DRAWERS, EXPERT_KEYFRAME_NAMES, instruction



def score(policy, rows: list[dict], steps: list[int], train_targets: dict[tuple[str, int], np.ndarray]
          ) -> list[dict]:
    """Per row: errors of select_action against the row's action (the next keyframe). `train_targets` holds the
    training positions per (task, keyframe step), since a multi-task dataset's step k is a different motion per
    task; (None, step) pools the tasks."""
    import torch

    from benchmarks.keyframe_errors import step_errors

    policy.eval()
    out = []
    with torch.inference_mode():
        for start in range(0, len(rows), 8):
            chunk = rows[start:start + 8]
            batch = torch.utils.data.default_collate(chunk)
            pred = policy.select_action(batch).numpy()
            for r, a, k in zip(chunk, pred, steps[start:start + 8]):
                target = r["action"].numpy()
                e = step_errors(a, target)
                known = train_targets.get((r["task"], k), train_targets.get((None, k)))
                e["to_training_cm"] = (float(np.linalg.norm(known - a[:3], axis=-1).min() * 100)
                                       if known is not None else float("nan"))
                e["step"], e["task"], e["position"] = k, r["task"], a[:3]
                out.append(e)
    policy.train()
    return out


def summarize(errors: list[dict]) -> dict:
    def stats(es):
        pos = np.array([e["position_cm"] for e in es])
        return {"n": len(es), "position_cm_median": float(np.median(pos)), "position_cm_mean": float(pos.mean()),
                "within_2cm": float((pos < 2).mean()),
                "rotation_deg_median": float(np.median([e["rotation_deg"] for e in es])),
                "gripper_accuracy": float(np.mean([e["gripper_ok"] for e in es])),
                "to_training_cm_median": float(np.nanmedian([e["to_training_cm"] for e in es]))}
    tasks = list(dict.fromkeys(e["task"] for e in errors))
    drawer_tasks = {instruction(d) for d in DRAWERS}
    names = EXPERT_KEYFRAME_NAMES if set(tasks) <= drawer_tasks else ()  # other tasks' steps go by number
    per_step = {names[k] if k < len(names) else f"step{k}": stats([e for e in errors if e["step"] == k])
                for k in sorted({e["step"] for e in errors})}
    summary = {"all": stats(errors), "per_step": per_step}
    if len(tasks) > 1:
        summary["per_task"] = {t: stats([e for e in errors if e["task"] == t]) for t in tasks}
    return summary


def training_targets(ds, per_task: bool = True) -> dict[tuple[str | None, int], np.ndarray]:
    """(n, 3) positions of a dataset's keyframe targets per (task, keyframe step), or with per_task=False per
    (None, step) over all its instructions (an RLBench task's variations); read from its columns, no images
    decoded."""
    cols = ds.hf_dataset.select_columns(["action", "task_index"]).with_format("numpy")[:]
    action, task_index = np.asarray(cols["action"]), np.asarray(cols["task_index"]).ravel()
    task_of = {int(i): t for t, i in zip(ds.meta.tasks.index, ds.meta.tasks["task_index"])}
    targets: dict[tuple[str | None, int], list] = {}
    for i, k in keyframe_rows(ds):
        targets.setdefault((task_of[int(task_index[i])] if per_task else None, k), []).append(action[i, :3])
    return {key: np.stack(v) for key, v in targets.items()}


def scoring_sets(train_ds, val_ds
                 ) -> tuple[list[dict], list[int], list[dict], list[int], dict[tuple[str, int], np.ndarray]]:
    """(training rows, training keyframe row ids, validation keyframe rows, their steps, training targets per (task,
    step))."""
    train_rows = load_rows(train_ds, list(range(len(train_ds))))
    val_kf = keyframe_rows(val_ds)
    return (train_rows, keyframe_rows(train_ds), load_rows(val_ds, [i for i, _ in val_kf]), [k for _, k in val_kf],
            training_targets(train_ds))


def score_checkpoint(checkpoint: Path, out: Path | None, train_data: Path = TRAIN_DATA,
                     policy_args: tuple[str, ...] = (), validation_data: Path = VALIDATION_DATA) -> dict:
    """Validation scores of a saved policy (table1 reports which checkpoint they would pick); `train_data` is
    the checkpoint's training set, whose targets give each prediction's distance to the nearest one. Any world's
    recorded demos score this way (a LIBERO policy on validation placements' demos, per task)."""
    from conversion.reader import open_dataset

    policy = load_policy(checkpoint, policy_args)
    val_ds = open_dataset("local/validation", validation_data)
    val_kf = keyframe_rows(val_ds)
    res = summarize(score(policy, load_rows(val_ds, [i for i, _ in val_kf]), [k for _, k in val_kf],
                          training_targets(open_dataset("local/train", train_data))))
    print(json.dumps(res["all"]))
    if out:
        out.write_text(json.dumps(res, indent=2))
    return res


def train_one(args: argparse.Namespace) -> int:
    """The worker: train one variant, score on the way, write JSON."""
    import torch

    from conversion.reader import open_dataset
    from lerobot_peract3d.configuration_peract3d import PerAct3DConfig
    from lerobot_peract3d.modeling_peract3d import PerAct3DPolicy

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    recipe = json.loads(Path(args.config).read_text())
    fields = {k: v for k, v in recipe["policy"].items() if k not in ("type", "push_to_hub")}
    fields.update(device="cpu", **json.loads(args.override or "{}"))
    fields.update(args.variant_fields)
    policy = PerAct3DPolicy(PerAct3DConfig(**fields))
    policy.train()
    optimizer = policy.config.get_optimizer_preset().build(policy.get_optim_params())
    sched_cfg = policy.config.get_scheduler_preset()
    scheduler = sched_cfg.build(optimizer, args.steps) if sched_cfg else None

    train_ds = open_dataset("local/open_drawer", args.train_data)
    val_ds = open_dataset("local/validation", VALIDATION_DATA)
    t0 = time.perf_counter()
    train_rows, train_kf, val_rows, val_steps, train_targets = scoring_sets(train_ds, val_ds)
    print(f"[{args.variant_name}] loaded {len(train_rows)} training rows, {len(val_rows)} validation keyframe rows "
          f"({time.perf_counter() - t0:.0f} s)", flush=True)

    def evaluate(step: int) -> dict:
        tr = score(policy, [train_rows[i] for i, _ in train_kf], [k for _, k in train_kf], train_targets)
        va = score(policy, val_rows, val_steps, train_targets)
        res = {"step": step, "train": summarize(tr), "validation": summarize(va)}
        pg_t, pg_v = res["train"]["per_step"]["pregrasp"], res["validation"]["per_step"]["pregrasp"]
        print(f"[{args.variant_name}] step {step}: pre-grasp median error train {pg_t['position_cm_median']:.1f} cm, "
              f"validation {pg_v['position_cm_median']:.1f} cm (to nearest training target "
              f"{pg_v['to_training_cm_median']:.1f} cm); all keyframes validation "
              f"{res['validation']['all']['position_cm_median']:.1f} cm, "
              f"{100 * res['validation']['all']['within_2cm']:.0f}% within 2 cm", flush=True)
        return res

    gen = torch.Generator().manual_seed(args.seed)
    curve, step_times = [], []
    for step in range(1, args.steps + 1):
        idx = torch.randint(len(train_rows), (args.batch_size,), generator=gen).tolist()
        batch = torch.utils.data.default_collate([train_rows[i] for i in idx])
        t = time.perf_counter()
        loss, info = policy.forward(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if scheduler is not None:
            scheduler.step()
        step_times.append(time.perf_counter() - t)
        if step % args.eval_every == 0 or step == args.steps:
            res = evaluate(step)
            res["loss"] = float(loss)
            res["translation_loss"] = info["translation"]
            curve.append(res)
    result = {"variant": args.variant_name, "fields": args.variant_fields, "config": args.config, "override": args.override, "steps": args.steps,
              "seconds_per_step_median": float(np.median(step_times)), "curve": curve,
              "parameters": sum(p.numel() for p in policy.parameters())}
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(result, indent=2))
    return 0


def report(results: list[dict]) -> str:
    lines = ["Learning curves (validation pre-grasp median error, cm; training in brackets):", ""]
    steps = sorted({c["step"] for r in results for c in r["curve"]})
    lines.append("| step | " + " | ".join(r["variant"] for r in results) + " |")
    lines.append("|---|" + "---|" * len(results))
    for s in steps:
        cells = []
        for r in results:
            c = next((c for c in r["curve"] if c["step"] == s), None)
            cells.append("-" if c is None else
                         f"{c['validation']['per_step']['pregrasp']['position_cm_median']:.1f} "
                         f"({c['train']['per_step']['pregrasp']['position_cm_median']:.1f})")
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    lines += ["", "Final, per keyframe step (validation demos; training demos' median error in brackets):", "",
              "| variant | step | n | position cm median (train) | within 2 cm | rotation deg median | gripper acc "
              "| to nearest training target cm |", "|---|---|---|---|---|---|---|---|"]
    for r in results:
        last = r["curve"][-1]
        for name, v in [*last["validation"]["per_step"].items(), ("all", last["validation"]["all"])]:
            t = last["train"]["per_step"].get(name, last["train"]["all"] if name == "all" else None)
            lines.append(f"| {r['variant']} | {name} | {v['n']} | {v['position_cm_median']:.1f} "
                         f"({t['position_cm_median']:.1f}) | {100 * v['within_2cm']:.0f}% | "
                         f"{v['rotation_deg_median']:.1f} | {v['gripper_accuracy']:.2f} | "
                         f"{v['to_training_cm_median']:.1f} |")
    lines += ["", "Seconds per training step (batch %s, 1 thread, median): " % results[0].get("batch_size", 8)
              + ", ".join(f"{r['variant']} {r['seconds_per_step_median']:.2f}" for r in results)]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.generalization", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--variants", nargs="+", default=["recipe"],
                    help="variants to train: 'recipe' (the config as it is) or names given with --variant")
    ap.add_argument("--variant", action="append", default=[], metavar="NAME=JSON",
                    help='a named set of policy fields, e.g. skip1=\'{"local_skip_radius": 1}\'')
    ap.add_argument("--config", default="configs/masked_reconstruction.json", help="the recipe to train with")
    ap.add_argument("--override", default=None, help="JSON of policy fields to override, e.g. '{\"augment\": false}'")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--eval-every", type=int, default=250)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--jobs", type=int, default=2, help="variants trained at once (one process each)")
    ap.add_argument("--out", type=Path, default=Path("outputs/generalization"))
    ap.add_argument("--checkpoint", type=Path, default=None,
                    help="only score this pretrained_model folder on the validation demos (JSON to --json)")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--policy-arg", action="append", default=[], metavar="KEY=VALUE",
                    help="with --checkpoint: override a policy config field, e.g. inference_shifts=1 (repeatable)")
    ap.add_argument("--train-data", type=Path, default=TRAIN_DATA,
                    help="the training demos (recorded with seeds 0-9 if missing, --drawer random)")
    ap.add_argument("--validation-data", type=Path, default=VALIDATION_DATA,
                    help="with --checkpoint: the demos to score on (e.g. a LIBERO recording of validation placements)")
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    variants = {"recipe": {}}
    for v in args.variant:
        name, _, fields = v.partition("=")
        variants[name] = json.loads(fields)
    unknown = [d for d in args.variants + ([args.worker] if args.worker else []) if d not in variants]
    if unknown:
        ap.error(f"unknown variants {unknown}: define them with --variant NAME=JSON")
    if args.policy_arg and not args.checkpoint:
        ap.error("--policy-arg applies to --checkpoint scoring only; a training run takes --override")
    if args.checkpoint:
        score_checkpoint(args.checkpoint, args.json, args.train_data, tuple(args.policy_arg), args.validation_data)
        return 0
    if args.worker:
        args.variant_name, args.json = args.worker, str(args.out / f"{args.worker}.json")
        args.variant_fields = variants[args.worker]
        return train_one(args)

    record_demos(args.train_data, "local/open_drawer", 0, 10)
    record_demos(VALIDATION_DATA, "local/validation", VALIDATION_SEED, VALIDATION_DEMOS)
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": str(args.threads)}
    procs, pending = [], list(args.variants)
    while pending or procs:
        while pending and len(procs) < args.jobs:
            d = pending.pop(0)
            cmd = [sys.executable, "-m", "benchmarks.generalization", "--worker", d, "--config", args.config,
                   "--steps", str(args.steps), "--eval-every", str(args.eval_every), "--batch-size",
                   str(args.batch_size), "--seed", str(args.seed), "--threads", str(args.threads),
                   "--out", str(args.out), "--train-data", str(args.train_data)]
            cmd += ["--override", args.override] if args.override else []
            cmd += [f"--variant={v}" for v in args.variant]
            procs.append((d, subprocess.Popen(cmd, env=env)))
        d, p = procs[0]
        if p.wait():
            raise RuntimeError(f"the {d} worker failed (exit {p.returncode})")
        procs.pop(0)
    results = [json.loads((args.out / f"{d}.json").read_text()) for d in args.variants]
    text = report(results)
    print("\n" + text)
    (args.out / "generalization.md").write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
