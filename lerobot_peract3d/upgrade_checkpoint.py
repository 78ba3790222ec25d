"""Upgrade a checkpoint saved with the two-channel coarse head (a `decoder` field in its config.json) in place.

    python -m lerobot_peract3d.upgrade_checkpoint <pretrained_model> [<pretrained_model> ...]

Those checkpoints computed a query decoder's translation logit beside the patch occupancy in one linear head; the
local decoder never read it. Upgrading drops that channel's weights and the `decoder` field, so the policy loads
and acts exactly as before. A checkpoint trained with decoder="query" cannot be upgraded: its translation came
from the dropped channel. Already upgraded checkpoints are left as they are.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

LEGACY_FIELD = "decoder"
HEAD, SCORER = "model.coarse_head", "model.coarse_dynamic"  # (2, d) rows: translation, occupancy; scorer interleaved
OCCUPANCY_ROW = 1


class UpgradeError(ValueError):
    pass


def upgrade(folder: Path) -> bool:
    """Upgrade one pretrained_model folder; False when there was nothing to do."""
    from safetensors.torch import load_file, save_file

    config_path, weights_path = folder / "config.json", folder / "model.safetensors"
    for path in (config_path, weights_path):
        if not path.is_file():
            raise UpgradeError(f"{path} not found: pass a pretrained_model folder")
    config = json.loads(config_path.read_text())
    if LEGACY_FIELD not in config:
        return False
    if config[LEGACY_FIELD] != "local":
        raise UpgradeError(f"{config_path}: decoder={config[LEGACY_FIELD]!r} took its translation from the channel "
                           "that no longer exists; only decoder='local' checkpoints can be upgraded")
    weights = load_file(weights_path)
    channels = weights[f"{HEAD}.weight"].shape[0]
    if channels not in (1, 2):
        raise UpgradeError(f"{weights_path}: {HEAD}.weight is {tuple(weights[f'{HEAD}.weight'].shape)}, not (2, d)")
    if channels == 2:  # (1: the weights were upgraded and the run stopped before the config was)
        row = slice(OCCUPANCY_ROW, OCCUPANCY_ROW + 1)
        weights[f"{HEAD}.weight"], weights[f"{HEAD}.bias"] = weights[f"{HEAD}.weight"][row], weights[f"{HEAD}.bias"][row]
        # the scorer's output was reshaped to (d, 2): its occupancy outputs are every second one
        weights[f"{SCORER}.weight"] = weights[f"{SCORER}.weight"][OCCUPANCY_ROW::2]
        weights[f"{SCORER}.bias"] = weights[f"{SCORER}.bias"][OCCUPANCY_ROW::2]
        save_file({k: v.contiguous() for k, v in weights.items()}, weights_path.with_suffix(".tmp"),
                  metadata={"format": "pt"})
        weights_path.with_suffix(".tmp").replace(weights_path)
    del config[LEGACY_FIELD]
    config_path.write_text(json.dumps(config, indent=4))
    return True


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m lerobot_peract3d.upgrade_checkpoint", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folders", nargs="+", type=Path, help="pretrained_model folders")
    args = ap.parse_args(argv)
    try:
        for folder in args.folders:
            print(f"{folder}: {'upgraded' if upgrade(folder) else 'already current'}")
    except UpgradeError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
