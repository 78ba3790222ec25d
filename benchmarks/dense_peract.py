"""A dense PerAct-style network of the same sizes as peract3d, for speed comparison only (not part of the plugin).

Our own implementation of PerAct's layer layout (read from its published configuration, no code copied):
  input  (B, 10, G, G, G) dense voxel grid (G = 100)
  1x1x1 conv 10 -> 64 at G^3 (+ LeakyReLU)                              d0: (B, 64, G^3)
  5^3 stride-5 conv 64 -> 64 (patchify)                                  (B, 64, (G/5)^3)
  proprio 4 -> 64, tiled, concatenated                                   (B, 128, (G/5)^3) -> 8000 tokens
  language tokens (our TextEncoder, 128-d) prepended, learned positional encoding over the whole sequence
  PerceiverIO: 64 latents x 64 cross-attend (1 head), 6 self-attention layers (8 heads x 64), tokens
    cross-attend back to the latents (decoder)                          (B, 128, (G/5)^3)
  upsampling: 5^3 conv 128 -> 64 at (G/5)^3, x5 trilinear upsampling, 5^3 conv 64 -> 64 at G^3,
    skip concatenation with d0 (128 ch), 3^3 conv 128 -> 64, 3^3 conv 64 -> 1 = translation heatmap (B, G^3)
  rotation / gripper / collision: an MLP over the max-pooled G^3 features and the pooled latents.
The two convolutions at G^3 of the upsampling path hold ~95% of the FLOPs (~1.0 and ~0.44 TFLOP per sample).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lerobot_peract3d.network import Block
from lerobot_peract3d.configuration_peract3d import PerAct3DConfig
from lerobot_peract3d.text import TextEncoder


def _conv(cin: int, cout: int, k: int, stride: int = 1, act: bool = True) -> nn.Module:
    conv = nn.Conv3d(cin, cout, k, stride=stride, padding=(k // 2) if stride == 1 else 0)
    return nn.Sequential(conv, nn.LeakyReLU(0.02)) if act else conv


class DensePerAct(nn.Module):
    def __init__(self, grid: int = 100, patch: int = 5, im_channels: int = 64, num_latents: int = 64,
                 latent_dim: int = 64, self_attn_layers: int = 6, self_heads: int = 8, self_dim_head: int = 64,
                 cross_dim_head: int = 64, rotation_bins: int = 72, proprio_dim: int = 4, dropout: float = 0.1):
        super().__init__()
        c = im_channels
        d = 2 * c  # token width: voxel features + tiled proprio
        self.grid, self.patch = grid, patch
        n_tokens = (grid // patch) ** 3
        self.input_conv = _conv(10, c, 1)
        self.patchify = _conv(c, c, patch, stride=patch)
        self.proprio = nn.Sequential(nn.Linear(proprio_dim, c), nn.LeakyReLU(0.02))
        self.text = TextEncoder(d, PerAct3DConfig.text_vocab_size, PerAct3DConfig.text_max_len)
        self.pos = nn.Parameter(torch.randn(n_tokens, d) * 0.02)
        self.latents = nn.Parameter(torch.randn(num_latents, latent_dim) * 0.02)
        self.encoder = Block(latent_dim, d, 1, cross_dim_head, dropout)
        self.layers = nn.ModuleList(Block(latent_dim, latent_dim, self_heads, self_dim_head, dropout)
                                    for _ in range(self_attn_layers))
        self.decoder = Block(d, latent_dim, 1, cross_dim_head, dropout)
        self.up_conv0 = _conv(d, c, patch)  # at (G/5)^3
        self.up_conv1 = _conv(c, c, patch)  # at G^3, after x5 trilinear upsampling
        self.final = _conv(2 * c, c, 3)  # after the skip concatenation with d0
        self.trans_head = _conv(c, 1, 3, act=False)
        self.action_mlp = nn.Sequential(nn.Linear(c + 2 * latent_dim, 256), nn.LeakyReLU(0.02),
                                        nn.Linear(256, 3 * rotation_bins + 4))
        self.rotation_bins = rotation_bins

    def forward(self, grid: Tensor, proprio: Tensor, texts: list[str]) -> tuple[Tensor, Tensor]:
        """grid (B, 10, G, G, G), proprio (B, 4) -> translation logits (B, G^3), other logits (B, 3 * bins + 4)."""
        b = grid.shape[0]
        d0 = self.input_conv(grid)  # (B, 64, G, G, G)
        x = self.patchify(d0)  # (B, 64, g, g, g)
        g = x.shape[-1]
        p = self.proprio(proprio)[:, :, None, None, None].expand(-1, -1, g, g, g)
        x = torch.cat([x, p], 1).flatten(2).transpose(1, 2)  # (B, g^3, 128)
        lang, lang_mask = self.text(texts, grid.device)  # (B, L, 128)
        tokens = torch.cat([lang, x + self.pos], 1)
        key_mask = torch.cat([lang_mask, torch.ones(b, x.shape[1], dtype=torch.bool, device=grid.device)], 1)
        z = self.encoder(self.latents.expand(b, -1, -1), tokens, key_mask)
        for layer in self.layers:
            z = layer(z)
        y = self.decoder(x, z)  # (B, g^3, 128)
        y = y.transpose(1, 2).reshape(b, -1, g, g, g)
        u = self.up_conv0(y)  # (B, 64, g, g, g)
        u = F.interpolate(u, scale_factor=self.patch, mode="trilinear", align_corners=False)  # (B, 64, G, G, G)
        u = self.up_conv1(u)
        f = self.final(torch.cat([u, d0], 1))  # (B, 64, G, G, G)
        trans = self.trans_head(f).flatten(1)  # (B, G^3)
        pooled = torch.cat([f.amax((2, 3, 4)), z.mean(1), z.amax(1)], -1)
        return trans, self.action_mlp(pooled)

    def loss(self, grid: Tensor, proprio: Tensor, texts: list[str], target_voxel: Tensor, target_rot: Tensor,
             target_grip: Tensor, target_coll: Tensor) -> Tensor:
        """PerAct's four cross-entropies (translation over all G^3 voxels, 3 euler axes, gripper, collision)."""
        trans, other = self(grid, proprio, texts)
        nb = self.rotation_bins
        rot = other[:, :3 * nb].reshape(-1, 3, nb)
        return (F.cross_entropy(trans, target_voxel) + F.cross_entropy(rot.flatten(0, 1), target_rot.flatten()) * 3
                + F.cross_entropy(other[:, 3 * nb:3 * nb + 2], target_grip)
                + F.cross_entropy(other[:, 3 * nb + 2:], target_coll))
