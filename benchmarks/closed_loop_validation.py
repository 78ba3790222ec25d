"""Closed-loop success on the validation seeds: the measure to choose designs on, never the evaluation seeds.

    python -m benchmarks.closed_loop_validation CHECKPOINT [CHECKPOINT ...] --episodes 10

Runs `lerobot-eval` on each checkpoint for every condition, on the validation demos' seeds (from 1000, with
`--env.seed_offset=0`): the cabinet poses of `data/validation_keyframes`, which are neither training seeds
(0-9) nor Table I's evaluation seeds (from 101000). The offline keyframe errors of `benchmarks.generalization`
are cheaper, but a closed-loop episode also scores the states the policy's own errors lead to. Prints one row
per checkpoint (success % per condition, its Wilson 95% interval, the average), then its success per target
drawer pooled over the conditions (episode i has seed first-seed + i, which draws its drawer); `--json`
writes them, with every episode's success. `--first-seed 1010 --episodes 10` runs the second ten.
`--policy-arg KEY=VALUE` overrides a policy config field in every run (`--policy.KEY=VALUE` of lerobot-eval),
e.g. `inference_shifts=3`, to measure an inference setting on the same checkpoints.
"""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from benchmarks.common import (
    SECOND_VALIDATION_SEED, VALIDATION_DEMOS, VALIDATION_SEED, drawer_table, evaluate, per_drawer, wilson,
)
from lerobot_peract3d import schema
from lerobot_peract3d.schema import CONDITIONS


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.closed_loop_validation", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoints", nargs="+", type=Path, help="pretrained_model folders")
    ap.add_argument("--episodes", type=int, default=10, help="episodes per condition (validation seeds from 1000)")
    ap.add_argument("--first-seed", type=int, default=VALIDATION_SEED,
                    help="seed of each condition's first episode; the validation demos' seeds run 1000-1039 "
                         "(two sets of 20)")
    ap.add_argument("--conditions", nargs="+", default=list(CONDITIONS), choices=list(CONDITIONS))
    ap.add_argument("--jobs", type=int, default=2, help="lerobot-eval processes at once, one thread each")
    ap.add_argument("--out", type=Path, default=Path("outputs/closed_loop_validation"))
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--policy-arg", action="append", default=[], metavar="KEY=VALUE",
                    help="override a policy config field for every run, e.g. inference_shifts=3 (repeatable)")
    args = ap.parse_args(argv)
    last = args.first_seed + args.episodes - 1
    if args.first_seed < VALIDATION_SEED or last >= schema.EVAL_SEED_OFFSET:
        ap.error(f"seeds {args.first_seed}-{last} are not validation seeds: they must lie in "
                 f"[{VALIDATION_SEED}, {schema.EVAL_SEED_OFFSET}) (training seeds below, evaluation seeds above)")
    if last >= SECOND_VALIDATION_SEED + VALIDATION_DEMOS:
        print(f"note: seeds past {SECOND_VALIDATION_SEED + VALIDATION_DEMOS - 1} have no recorded validation demo "
              "(still not eval seeds)")
    # .../<run>/train/checkpoints/<step>/pretrained_model -> "<i>_<run>_<step>"
    names = [f"{i}_{c.parts[-5]}_{c.parts[-2]}" if len(c.parts) >= 5 else f"{i}_{c.name}"
             for i, c in enumerate(args.checkpoints)]
    with ThreadPoolExecutor(args.jobs) as pool:
        runs = {(n, c): pool.submit(evaluate, ckpt, c, args.episodes, args.out / n / c, seed=args.first_seed,
                                    seed_offset=0, threads=1,
                                    policy_args=tuple(args.policy_arg))
                for n, ckpt in zip(names, args.checkpoints) for c in args.conditions}
    results = {}
    for n, ckpt in zip(names, args.checkpoints):
        cells, by_condition = {}, {}
        for c in args.conditions:
            ok = by_condition[c] = runs[(n, c)].result()
            cells[c] = {"successes": sum(ok), "episodes": len(ok), "pc_success": 100 * sum(ok) / len(ok),
                        "wilson95": [round(x, 1) for x in wilson(sum(ok), len(ok))], "per_episode": ok}
        avg = sum(v["pc_success"] for v in cells.values()) / len(cells)
        results[str(ckpt)] = {"cells": cells, "average": avg, "per_drawer": per_drawer(by_condition, args.first_seed)}
    header = "| checkpoint | " + " | ".join(args.conditions) + " | average |"
    print(header + "\n|" + "---|" * (len(args.conditions) + 2))
    for ckpt, r in results.items():
        row = " | ".join(f"{v['pc_success']:.0f} [{v['wilson95'][0]:.0f}-{v['wilson95'][1]:.0f}]"
                         for v in r["cells"].values())
        print(f"| {ckpt} | {row} | {r['average']:.1f} |")
    print("\n" + drawer_table(results))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        summary = {"episodes": args.episodes, "seed": args.first_seed, "policy_args": args.policy_arg,
                   "results": results}
        args.json.write_text(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
