"""The policy plugin works where no simulator is installed (`pip install .` without the `sim` extra): LeRobot
discovers `peract3d`, and the policy trains a step and acts, with robosuite, mujoco and h5py unimportable."""

import subprocess
import sys
import textwrap
from pathlib import Path

BLOCKED = ("robosuite", "mujoco", "h5py")
TESTS = str(Path(__file__).resolve().parent)  # for the synthetic scene

PROGRAM = textwrap.dedent(f"""
    import importlib.abc, sys

    class NoSimulator(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in {BLOCKED!r}:
                raise ModuleNotFoundError(f"No module named {{name!r}} (blocked: no simulator installed)")
            return None

    sys.meta_path.insert(0, NoSimulator())
    sys.path.insert(0, {TESTS!r})

    import torch
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()  # what lerobot-train does first: imports lerobot_policy_* distributions
    import lerobot_policy_peract3d  # noqa: F401
    assert "peract3d" in PreTrainedConfig.get_known_choices(), PreTrainedConfig.get_known_choices()

    from synthetic_scene import frame, to_policy_batch
    from lerobot_peract3d.modeling_peract3d import PerAct3DPolicy
    from lerobot_peract3d.processor_peract3d import make_peract3d_pre_post_processors

    cfg = PreTrainedConfig.get_choice_class("peract3d")(device="cpu", voxel_size=40, num_latents=8, latent_dim=32,
                                                        token_dim=32, self_attn_layers=1, head_hidden_dim=32)
    policy = PerAct3DPolicy(cfg)
    make_peract3d_pre_post_processors(cfg)
    batch = to_policy_batch([frame(seed=0), frame(seed=1)])
    loss, _ = policy.forward(batch)
    loss.backward()
    action = policy.eval().select_action(batch)
    assert action.shape == (2, 9) and torch.isfinite(action).all()
    leaked = sorted(m for m in sys.modules if m.split(".")[0] in {BLOCKED!r})
    assert not leaked, leaked
    print("ok")
""")


def test_policy_plugin_needs_no_simulator():
    r = subprocess.run([sys.executable, "-c", PROGRAM], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and r.stdout.strip().endswith("ok"), r.stdout[-2000:] + r.stderr[-4000:]
