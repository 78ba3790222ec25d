"""The dense PerAct-style speed baseline (benchmarks/dense_peract.py) has PerAct's layer layout and trains."""

import torch

from benchmarks.dense_peract import DensePerAct
from lerobot_peract3d.voxelizer import Voxelizer


def test_dense_baseline_layout_and_backward():
    torch.manual_seed(0)
    net = DensePerAct(grid=20, self_attn_layers=1)
    convs = [m for m in net.modules() if isinstance(m, torch.nn.Conv3d)]
    # 1x1x1 10->64, 5^3 stride-5 patchify, 5^3 at 4^3, 5^3 after upsampling, 3^3 after the skip concat, 3^3 -> 1
    assert [(c.in_channels, c.out_channels, c.kernel_size[0], c.stride[0]) for c in convs] == [
        (10, 64, 1, 1), (64, 64, 5, 5), (128, 64, 5, 1), (64, 64, 5, 1), (128, 64, 3, 1), (64, 1, 3, 1)]
    grid = Voxelizer((0, 0, 0, 1, 1, 1), 20, 5)(torch.rand(2, 500, 3), torch.rand(2, 500, 3) * 2 - 1).dense()
    trans, other = net(grid, torch.zeros(2, 4), ["open the top drawer", "open the bottom drawer"])
    assert trans.shape == (2, 20**3) and other.shape == (2, 3 * 72 + 4)
    loss = net.loss(grid, torch.zeros(2, 4), ["a", "b"], torch.tensor([5, 7000]), torch.zeros(2, 3, dtype=torch.long),
                    torch.tensor([0, 1]), torch.tensor([1, 0]))
    loss.backward()
    assert torch.isfinite(loss) and net.input_conv[0].weight.grad.abs().sum() > 0
