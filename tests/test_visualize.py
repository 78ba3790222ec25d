"""`python -m lerobot_peract3d.visualize` on a tiny saved checkpoint and a real recorded frame, and the
`PerAct3DPolicy.reconstruct` it draws from."""

import re

import torch

from tiny_configs import RECORDED_REPO, TINY_POLICY

from lerobot_peract3d import visualize
from lerobot_peract3d.configuration_peract3d import PerAct3DConfig
from lerobot_peract3d.modeling_peract3d import PerAct3DPolicy
from lerobot_peract3d.observation import batch_to_points
from lerobot_peract3d.voxelizer import patch_major_to_raster


def test_writes_a_png_from_a_saved_checkpoint(recorded_dataset, tmp_path, capsys):
    torch.manual_seed(0)
    PerAct3DPolicy(PerAct3DConfig(**TINY_POLICY)).save_pretrained(tmp_path / "ckpt")
    out = tmp_path / "fig" / "fig2.png"
    argv = ["--checkpoint", str(tmp_path / "ckpt"), "--dataset", str(recorded_dataset), "--repo-id", RECORDED_REPO,
            "--episode", "1", "--frame", "5", "--out", str(out)]
    assert visualize.main(argv) == 0
    printed = capsys.readouterr().out
    # the picture's input panel shows that frame's grid: the count it prints is the policy's own voxelization
    batch, _ = visualize.load_frame(recorded_dataset, 5, 1, RECORDED_REPO)
    policy = PerAct3DPolicy(PerAct3DConfig(**TINY_POLICY))
    obs = batch_to_points(batch, policy.config)
    occupied = int(policy.voxelizer(obs.points, obs.colors, obs.valid).voxel_occupied.sum())
    assert re.search(r"frame \d+: (\d+) occupied voxels", printed).group(1) == str(occupied) and occupied > 1000
    from PIL import Image

    with Image.open(out) as im:
        assert im.size == (1760, 506)  # four panels, 16 x 4.6 in at 110 dpi
    assert visualize.main(["--checkpoint", str(tmp_path), "--dataset", str(recorded_dataset)]) == 2  # no config.json


def test_reconstruct_agrees_with_select_action(recorded_dataset):
    batch, _ = visualize.load_frame(recorded_dataset, 30, None, RECORDED_REPO)
    torch.manual_seed(0)
    # reconstruct scores every patch; with every patch a candidate select_action is the same exact argmax
    policy = PerAct3DPolicy(PerAct3DConfig(**TINY_POLICY, inference_patches=(40 // 5) ** 3)).eval()
    rec = policy.reconstruct(batch)
    g3 = policy.config.voxel_size**3
    assert rec.occupancy.shape == (1, g3) and rec.rgb.shape == (1, g3, 3) and rec.translation_log_probs.shape == (1, g3)
    assert ((rec.occupancy >= 0) & (rec.occupancy <= 1)).all()
    torch.testing.assert_close(rec.translation_log_probs.exp().sum(-1), torch.ones(1))
    torch.testing.assert_close(rec.action, policy.select_action(batch), rtol=0, atol=0)
    g, p = policy.config.voxel_size, policy.config.patch_size
    occupied = patch_major_to_raster(rec.voxels.occupancy.flatten(1), g, p)  # (1, G, G, G)
    assert torch.equal(occupied, rec.voxels.dense()[:, 6] > 0) and occupied.any()
    hidden = torch.ones(1, (policy.config.voxel_size // policy.config.patch_size) ** 3, dtype=torch.bool)
    masked = policy.reconstruct(batch, hidden)  # every patch hidden: the prediction must change
    assert not torch.equal(masked.occupancy, rec.occupancy)
