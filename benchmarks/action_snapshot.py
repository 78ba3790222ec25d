"""select_action's outputs on every row of a dataset, saved to a file: run it with two versions of the code on
one checkpoint and compare the files to show a change leaves the policy's actions bit-identical.

    python -m benchmarks.action_snapshot <checkpoint> <dataset root> <out.pt>
    PYTHONPATH=<other worktree> python -m benchmarks.action_snapshot <checkpoint> <dataset root> <other.pt>
    python -c "import torch; print(torch.equal(torch.load('out.pt'), torch.load('other.pt')))"
"""

from __future__ import annotations

import sys


def main(argv=None) -> int:
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_pre_post_processors

    import lerobot_peract3d
    import lerobot_policy_peract3d  # noqa: F401  (registers the policy, as LeRobot's CLIs do)
    from lerobot_peract3d.modeling_peract3d import PerAct3DPolicy

    ckpt, root, out = (argv if argv is not None else sys.argv[1:])[:3]
    print(f"peract3d from {lerobot_peract3d.__file__}")
    torch.set_num_threads(1)
    policy = PerAct3DPolicy.from_pretrained(ckpt)
    pre, _ = make_pre_post_processors(policy.config, pretrained_path=ckpt)
    ds = LeRobotDataset("local/snapshot", root=root, depth_output_unit="m")
    actions = []
    for start in range(0, len(ds), 8):
        rows = [ds[i] for i in range(start, min(start + 8, len(ds)))]
        actions.append(policy.select_action(pre(torch.utils.data.default_collate(rows))))
    torch.save(torch.cat(actions), out)
    print(f"{out}: select_action on {len(ds)} rows")
    return 0


if __name__ == "__main__":
    sys.exit(main())
