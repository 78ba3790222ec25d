"""Average the weights of the last checkpoints of one lerobot-train run into one policy folder.

    python -m lerobot_peract3d.checkpoint_average outputs/train/masked_reconstruction [--steps 1500 2000 2500]
    lerobot-eval --policy.path=outputs/train/masked_reconstruction/checkpoints/average_001500-002500/pretrained_model ...

Late checkpoints of one training differ by the optimizer's noise, and which one a run happens to end on moves its
closed-loop success; their mean is one policy that does not depend on where training stopped (measured in
docs/results/seed_robustness.md). The run must have saved them: `--save_freq=250` with the recipe's 2500 steps.
By default the checkpoints of the last 40 % of the run are averaged. Every weight is a float and the network has
LayerNorms only, so no running statistic needs re-estimating. The folder is the last checkpoint's (config,
processors and their normalization statistics) with the averaged model.safetensors.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path

TAIL_FRACTION = 0.4  # default: the checkpoints in the last 40 % of the run's steps
WEIGHTS = "model.safetensors"


class AverageError(ValueError):
    pass


def saved_steps(run_dir: Path) -> list[int]:
    """The steps of a run's saved checkpoints (checkpoints/NNNNNN/pretrained_model), in order."""
    folder = run_dir / "checkpoints"
    if not folder.is_dir():
        raise AverageError(f"{folder} not found: pass a lerobot-train --output_dir")
    return sorted(int(p.parent.name) for p in folder.glob("*/pretrained_model") if p.parent.name.isdigit())


def tail_steps(steps: list[int], fraction: float = TAIL_FRACTION) -> list[int]:
    """The saved steps at or after (1 - fraction) of the last one."""
    return [s for s in steps if s >= (1 - fraction) * steps[-1]]


def default_out(run_dir: Path, steps: list[int]) -> Path:
    """Where the average of `steps` goes unless told: checkpoints/average_FIRST-LAST/pretrained_model."""
    return run_dir / "checkpoints" / f"average_{min(steps):06d}-{max(steps):06d}" / "pretrained_model"


def average(run_dir: Path, steps: list[int], out: Path | None = None) -> Path:
    """Write the averaged policy folder (default checkpoints/average_FIRST-LAST/pretrained_model); its path."""
    import torch
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    if len(steps) < 2:
        raise AverageError(f"{run_dir}: {len(steps)} checkpoint(s) to average ({steps}); train with a smaller "
                           "--save_freq (e.g. 250) so that the run saves several")
    steps = sorted(steps)
    folders = [run_dir / "checkpoints" / f"{s:06d}" / "pretrained_model" for s in steps]
    for f in folders:
        if not (f / WEIGHTS).is_file():
            raise AverageError(f"{f / WEIGHTS} not found (saved steps: {saved_steps(run_dir)})")
    configs = [json.loads((f / "config.json").read_text()) for f in folders]
    for f, c in zip(folders[:-1], configs[:-1]):
        differ = sorted(k for k in c.keys() | configs[-1].keys() if c.get(k) != configs[-1].get(k))
        if differ:
            raise AverageError(f"{f / 'config.json'} differs from {folders[-1] / 'config.json'} in {differ}: "
                               "only checkpoints of one training can be averaged")
    last = load_file(folders[-1] / WEIGHTS)
    total = {k: v.double() if v.is_floating_point() else v for k, v in last.items()}
    for f in folders[:-1]:
        weights = load_file(f / WEIGHTS)
        if weights.keys() != last.keys():
            odd = sorted(weights.keys() ^ last.keys())
            raise AverageError(f"{f / WEIGHTS} and {folders[-1] / WEIGHTS} hold other weights, e.g. {odd[:3]}")
        for k, v in weights.items():
            if v.shape != last[k].shape or v.dtype != last[k].dtype:
                raise AverageError(f"{f / WEIGHTS}: {k} is {tuple(v.shape)} {v.dtype}, "
                                   f"{tuple(last[k].shape)} {last[k].dtype} in {folders[-1] / WEIGHTS}")
            if v.is_floating_point():
                total[k] += v.double()
            elif not torch.equal(v, last[k]):
                raise AverageError(f"{f / WEIGHTS}: integer tensor {k} differs between checkpoints")
    mean = {k: (v / len(folders)).to(last[k].dtype) if v.is_floating_point() else v for k, v in total.items()}
    with safe_open(folders[-1] / WEIGHTS, "pt") as f:
        metadata = dict(f.metadata() or {})
    metadata["averaged_steps"] = json.dumps(steps)

    out = out or default_out(run_dir, steps)
    if out.exists():
        raise AverageError(f"{out} exists: remove it or pass another --out")
    out.parent.mkdir(parents=True, exist_ok=True)
    # written beside its place and renamed, so an interrupted run leaves no half-written policy folder
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=".average-"))
    try:
        shutil.copytree(folders[-1], tmp, dirs_exist_ok=True)
        save_file({k: v.contiguous() for k, v in mean.items()}, tmp / WEIGHTS, metadata=metadata)
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m lerobot_peract3d.checkpoint_average", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dir", type=Path, help="a lerobot-train --output_dir")
    ap.add_argument("--steps", nargs="+", type=int, default=None,
                    help=f"the checkpoints' steps (default: those in the last {TAIL_FRACTION:.0%} of the run)")
    ap.add_argument("--out", type=Path, default=None,
                    help="the policy folder to write (default: checkpoints/average_FIRST-LAST/pretrained_model)")
    args = ap.parse_args(argv)
    try:
        steps = args.steps or tail_steps(saved_steps(args.run_dir))
        out = average(args.run_dir, steps, args.out)
    except AverageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"{out}: the mean of steps {sorted(steps)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
