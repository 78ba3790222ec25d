"""PerceiverIO for PerAct with masked 3D reconstruction, shaped for CPU speed.

Same objectives and 100^3 output resolution as PerAct, different compute:
- patchify = one linear map of each 5^3 x 10 patch (what PerAct's 5^3 stride-5 conv computes), applied only
  to the patches that hold points and are not masked; the encoder sees those tokens (padded to the batch max
  with a key-padding mask) plus one proprio token and the language tokens; as in PerAct, the proprio embedding
  is also added to every patch token and every decoder query;
- the 64 x 64 latents cross-attend to them (1 head), then 6 self-attention layers (8 heads);
- an MAE-style decoder: one query per patch (all P^3 = 8000) = positional embedding + proprio + content, where content
  is the patch's own input token if it was visible, a learned `mask_token` if it was masked, and a learned
  `empty_token` if it was visible but empty. The queries cross-attend to the latents (1 head).
  Outputs are hierarchical, which is what makes a 10^6-voxel output affordable on a CPU:
  * coarse, for every patch: one translation logit and one occupancy logit, linear in the decoded query,
    plus a per-sample linear scorer of the query built from the pooled latents and instruction (so the
    instruction can pick patches directly). Being linear, these are computed from a position table and a
    content table without ever building the (B, 8000, d) query tensor;
  * fine, only for the patches that need it: an MLP on the decoded query, then per-voxel heads with 125
    translation-offset logits, 125 occupancy logits and 125 x 3 RGB values (MAE-style light linear heads).
  Translation log p(voxel) = log_softmax over patches + log_softmax over the patch's 125 offsets: a proper
  distribution over all 10^6 voxels whose cross-entropy needs the fine head only at the target patch.
  Occupancy p(voxel) = p(patch occupied) * p(voxel occupied | patch occupied): the fine head runs on the
  occupied patches only (visible or masked). At inference the fine head runs on every patch (exact argmax).
  This replaces PerAct's 100^3 convolutional upsampler, where ~95% of its FLOPs go.
- rotation (3 x 72), gripper (2) and collision (2) logits come from an MLP over the mean- and max-pooled
  latents, the proprio embedding, the pooled language and, like PerAct's features at its translation
  heatmap, the decoded feature of the patch holding the next gripper position (the target's in training,
  the argmax voxel's at inference): the handle's local geometry is what sets the grasp's yaw.
- attention dropout applies in the encoder and latent layers; the decoder's (B, 8000, 64) attention map is
  left undropped (sampling that mask alone cost ~15% of a CPU training step).
Sizes: B batch, V occupied patches in the batch, N visible tokens per sample (padded), L language tokens.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lerobot_peract3d.text import TextEncoder
from lerobot_peract3d.voxelizer import NUM_FEATURES


@dataclass
class NetworkConfig:
    """The network's sizes. Their defaults live in one place, PerAct3DConfig: build this with `from_policy_config`."""

    grid: int
    patch: int
    token_dim: int
    num_latents: int
    latent_dim: int
    cross_heads: int
    cross_dim_head: int
    self_attn_layers: int
    self_heads: int
    self_dim_head: int
    decoder_dim_head: int
    decoder_ff_mult: int
    input_dropout: float
    attn_dropout: float
    rotation_bins: int
    proprio_dim: int
    text_vocab_size: int
    text_max_len: int
    head_hidden_dim: int

    @classmethod
    def from_policy_config(cls, config, rotation_bins: int, proprio_dim: int = 4) -> "NetworkConfig":
        """Sizes from a PerAct3DConfig (the policy config names the grid and patch `voxel_size`, `patch_size`)."""
        shared = {f.name: getattr(config, f.name) for f in fields(cls)
                  if f.name not in ("grid", "patch", "rotation_bins", "proprio_dim")}
        return cls(grid=config.voxel_size, patch=config.patch_size, rotation_bins=rotation_bins,
                   proprio_dim=proprio_dim, **shared)


@dataclass
class NetworkOutput:
    translation_patch: Tensor  # (B, P^3) patch logits
    translation_offset: Tensor  # (B, p^3) at `offset_patch`, or (B, P^3, p^3) for every patch
    rotation: Tensor  # (B, 3, bins)
    gripper: Tensor  # (B, 2)
    collision: Tensor  # (B, 2)
    occupancy_patch: Tensor | None  # (B, P^3) logits, when asked for
    occupancy_voxel: Tensor | None  # (R, p^3) logits for the requested patch rows
    rgb: Tensor | None  # (R, p^3, 3) in (-1, 1) for the requested patch rows

    def translation_log_probs(self) -> Tensor:
        """(B, G^3) log p(voxel) over patch-major voxel ids; needs offsets for every patch (inference)."""
        if self.translation_offset.dim() != 3:
            raise ValueError("translation offsets were computed for one patch per sample only")
        lp = self.translation_patch.log_softmax(-1)[..., None] + self.translation_offset.log_softmax(-1)
        return lp.flatten(1)


class Attention(nn.Module):
    """Multi-head attention of queries (B, Q, q_dim) over a context (B, K, kv_dim), optional key mask (B, K)."""

    def __init__(self, q_dim: int, kv_dim: int, heads: int, dim_head: int, dropout: float):
        super().__init__()
        inner = heads * dim_head
        self.heads, self.dropout = heads, dropout
        self.to_q = nn.Linear(q_dim, inner, bias=False)
        self.to_kv = nn.Linear(kv_dim, 2 * inner, bias=False)
        self.out = nn.Linear(inner, q_dim)

    def forward(self, x: Tensor, context: Tensor, key_mask: Tensor | None = None) -> Tensor:
        b, nq, _ = x.shape
        h = self.heads
        q = self.to_q(x).reshape(b, nq, h, -1).transpose(1, 2)  # (B, h, Q, d)
        k, v = self.to_kv(context).reshape(b, context.shape[1], 2, h, -1).permute(2, 0, 3, 1, 4)  # (B, h, K, d)
        mask = None if key_mask is None else key_mask[:, None, None, :]  # (B, 1, 1, K) True = attend
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask,
                                           dropout_p=self.dropout if self.training else 0.0)  # (B, h, Q, d)
        return self.out(y.transpose(1, 2).reshape(b, nq, -1))


class FeedForward(nn.Sequential):
    def __init__(self, dim: int, mult: int):
        super().__init__(nn.LayerNorm(dim), nn.Linear(dim, dim * mult), nn.GELU(), nn.Linear(dim * mult, dim))


class Block(nn.Module):
    """Pre-norm attention (self- or cross-) followed by a feed-forward, both residual."""

    def __init__(self, q_dim: int, kv_dim: int, heads: int, dim_head: int, dropout: float, ff_mult: int = 4):
        super().__init__()
        self.norm_q, self.norm_kv = nn.LayerNorm(q_dim), nn.LayerNorm(kv_dim)
        self.attn = Attention(q_dim, kv_dim, heads, dim_head, dropout)
        self.ff = FeedForward(q_dim, ff_mult)

    def forward(self, x: Tensor, context: Tensor | None = None, key_mask: Tensor | None = None) -> Tensor:
        ctx = self.norm_kv(x if context is None else context)
        x = x + self.attn(self.norm_q(x), ctx, key_mask)
        return x + self.ff(x)


def _pack(sample: Tensor, batch_size: int) -> tuple[Tensor, Tensor, int]:
    """Rows sorted by sample -> (slot of each row within its sample, counts (B,), max count)."""
    counts = torch.bincount(sample, minlength=batch_size)  # (B,)
    slot = torch.arange(sample.numel(), device=sample.device) - (torch.cumsum(counts, 0) - counts)[sample]
    return slot, counts, int(counts.max()) if sample.numel() else 0


class PerAct3DNetwork(nn.Module):
    def __init__(self, cfg: NetworkConfig):
        super().__init__()
        self.cfg = cfg
        p3 = cfg.patch**3
        self.num_patches = (cfg.grid // cfg.patch) ** 3
        d, dl, dh = cfg.token_dim, cfg.latent_dim, cfg.decoder_dim_head
        self.patch_embed = nn.Linear(p3 * NUM_FEATURES, d)  # == PerAct's 5^3 stride-5 conv on one patch
        self.patch_pos = nn.Parameter(torch.randn(self.num_patches, d) * 0.02)  # (P^3, d)
        self.proprio_embed = nn.Linear(cfg.proprio_dim, d)
        self.text = TextEncoder(d, cfg.text_vocab_size, cfg.text_max_len)
        self.input_dropout = nn.Dropout(cfg.input_dropout)
        self.latents = nn.Parameter(torch.randn(cfg.num_latents, dl) * 0.02)  # (L_lat, dl)
        self.encoder = Block(dl, d, cfg.cross_heads, cfg.cross_dim_head, cfg.attn_dropout)
        self.layers = nn.ModuleList(Block(dl, dl, cfg.self_heads, cfg.self_dim_head, cfg.attn_dropout)
                                    for _ in range(cfg.self_attn_layers))
        # decoder: single-head cross-attention of patch queries over the latents, written out so the coarse
        # outputs never materialize the (B, P^3, d) attention output
        self.mask_token = nn.Parameter(torch.randn(d) * 0.02)
        self.empty_token = nn.Parameter(torch.randn(d) * 0.02)
        self.dec_norm_kv = nn.LayerNorm(dl)
        self.dec_q = nn.Linear(d, dh, bias=False)
        self.dec_kv = nn.Linear(dl, 2 * dh, bias=False)
        self.dec_out = nn.Linear(dh, d)
        self.coarse_head = nn.Linear(d, 2)  # translation patch logit, occupancy patch logit
        # plus a per-sample linear scorer of the queries made from the pooled scene + instruction: lets the
        # instruction pick patches directly ("top" vs "bottom" drawer) at the cost of one (B, P^3, d) bmm
        self.coarse_dynamic = nn.Linear(2 * dl + 2 * d, 2 * d)
        self.fine_mlp = FeedForward(d, cfg.decoder_ff_mult)
        self.fine_norm = nn.LayerNorm(d)
        self.offset_head = nn.Linear(d, p3)
        self.occupancy_head = nn.Linear(d, p3)
        self.rgb_head = nn.Linear(d, p3 * 3)
        self.action_mlp = nn.Sequential(
            nn.Linear(2 * dl + 3 * d, cfg.head_hidden_dim), nn.GELU(),
            nn.Linear(cfg.head_hidden_dim, cfg.head_hidden_dim), nn.GELU(),
            nn.Linear(cfg.head_hidden_dim, 3 * cfg.rotation_bins + 4),
        )

    def forward(self, patch_features: Tensor, patch_sample: Tensor, patch_id: Tensor, visible: Tensor,
                hidden: Tensor | None, proprio: Tensor, texts: list[str], *, offset_patch: Tensor | None = None,
                occupancy: bool = False, recon_rows: Tensor | None = None) -> NetworkOutput:
        """patch_features (V, p^3, 10), patch_sample/patch_id/visible (V,), hidden (B, P^3) bool or None,
        proprio (B, 4), texts: B strings.
        offset_patch (B,): the one patch per sample to compute translation offsets at (training: the target's);
        None computes them at every patch. occupancy: also return patch occupancy logits. recon_rows (R,):
        rows of the V occupied patches to return per-voxel occupancy and RGB for (sorted by sample)."""
        b, dev = proprio.shape[0], proprio.device
        d = self.cfg.token_dim

        # ---- input tokens: visible occupied patches, packed per sample and padded ----
        rows = visible.nonzero().flatten()  # (Nv,) sorted by sample
        s, pid = patch_sample[rows], patch_id[rows]
        tok = self.patch_embed(patch_features[rows].flatten(1))  # (Nv, d) content of each visible patch
        slot, _, n_max = _pack(s, b)
        patches = torch.zeros(b, n_max, d, device=dev, dtype=tok.dtype)  # (B, N, d)
        prop = self.proprio_embed(proprio)[:, None]  # (B, 1, d)
        # as in PerAct, every patch token carries the proprio (gripper state, time): the phase of the task is
        # what tells the settled arm's "where next" apart at consecutive keyframes
        patches[s, slot] = tok + self.patch_pos[pid] + prop[s, 0]
        patch_mask = torch.zeros(b, n_max, dtype=torch.bool, device=dev)
        patch_mask[s, slot] = True
        lang, lang_mask = self.text(texts, dev)  # (B, L, d), (B, L)
        tokens = self.input_dropout(torch.cat([lang, prop, patches], 1))  # (B, L + 1 + N, d)
        key_mask = torch.cat([lang_mask, torch.ones(b, 1, dtype=torch.bool, device=dev), patch_mask], 1)

        # ---- latent transformer ----
        z = self.encoder(self.latents.expand(b, -1, -1), tokens, key_mask)  # (B, L_lat, dl)
        for layer in self.layers:
            z = layer(z)

        # ---- decoder, coarse: every patch ----
        # A query is q = pos + content, content one of: empty token, mask token, a visible patch's own token.
        # Every map of q used for all patches is linear, so it splits into a batch-independent map of the
        # positions plus a small table of mapped contents: the (B, P^3, d) query tensor is never built.
        n = self.num_patches
        table = torch.cat([self.empty_token[None], self.mask_token[None], tok], 0)  # (2 + Nv, d) contents
        kind = hidden.long() if hidden is not None else torch.zeros(b, n, dtype=torch.long, device=dev)
        kind = kind.index_put((s, pid), torch.arange(rows.numel(), device=dev) + 2)  # (B, P^3) row of table
        k, v = self.dec_kv(self.dec_norm_kv(z)).chunk(2, -1)  # (B, L_lat, dh) each
        # queries carry the proprio too (PerAct's decoder skip-connects its proprio-tiled input features)
        qp = self.dec_q(table)[kind] + self.dec_q(self.patch_pos) + self.dec_q(prop)  # (B, P^3, dh) = dec_q(q)
        attn = torch.softmax(qp @ k.transpose(1, 2) * k.shape[-1] ** -0.5, -1)  # (B, P^3, L_lat)
        vo = v @ self.dec_out.weight.T  # (B, L_lat, d): values already mapped to the query space
        lang_pool = (lang * lang_mask[..., None]).sum(1) / lang_mask.sum(1, keepdim=True).clamp(min=1)  # (B, d)
        pooled = torch.cat([z.mean(1), z.amax(1), prop[:, 0], lang_pool], -1)  # (B, 2 dl + 2 d)
        # coarse = head(q + attn @ vo + out_bias) + q . dynamic(pooled)
        w_head = self.coarse_head.weight  # (2, d)
        w_dyn = self.coarse_dynamic(pooled).reshape(b, d, 2) * d**-0.5  # (B, d, 2) per-sample scorer
        dyn_table = (table @ w_dyn).gather(1, kind[..., None].expand(-1, -1, 2))  # (B, P^3, 2)
        coarse = (F.linear(table, w_head)[kind] + self.coarse_head(self.patch_pos)  # head(q)
                  + attn @ (vo @ w_head.T) + self.dec_out.bias @ w_head.T  # head(attention output)
                  + dyn_table + self.patch_pos @ w_dyn  # q . dynamic, content and position parts
                  + F.linear(prop, w_head) + prop @ w_dyn)  # (B, P^3, 2); the proprio part of q, per sample

        def fine(rs: Tensor, ps: Tensor) -> Tensor:
            """Decoded + refined features (R, d) of patches ps of samples rs (rows sorted by sample)."""
            sl, _, r_max = _pack(rs, b)
            a = torch.zeros(b, r_max, attn.shape[-1], device=dev, dtype=attn.dtype)
            a[rs, sl] = attn[rs, ps]
            y = table[kind[rs, ps]] + self.patch_pos[ps] + prop[rs, 0] + (a @ vo)[rs, sl] + self.dec_out.bias  # (R, d)
            return self.fine_norm(y + self.fine_mlp(y))

        samples = torch.arange(b, device=dev)
        if offset_patch is None:  # every patch: exact argmax over all voxels at inference
            y = table[kind] + self.patch_pos + prop + attn @ vo + self.dec_out.bias  # (B, P^3, d)
            y = self.fine_norm(y + self.fine_mlp(y))
            offsets = self.offset_head(y)  # (B, P^3, p^3)
            lp = coarse[..., :1].log_softmax(1) + offsets.log_softmax(-1)  # (B, P^3, p^3) log p(voxel)
            local = y[samples, lp.flatten(1).argmax(-1) // offsets.shape[-1]]  # (B, d) at the chosen voxel's patch
        else:
            local = fine(samples, offset_patch)  # (B, d) at the target's patch (teacher forcing)
            offsets = self.offset_head(local)  # (B, p^3)
        occ_voxel = rgb = None
        if recon_rows is not None:
            yr = fine(patch_sample[recon_rows], patch_id[recon_rows])  # (R, d)
            occ_voxel = self.occupancy_head(yr)  # (R, p^3)
            rgb = torch.tanh(self.rgb_head(yr)).reshape(recon_rows.numel(), self.cfg.patch**3, 3)  # (R, p^3, 3)

        # ---- rotation / gripper / collision from pooled features ----
        out = self.action_mlp(torch.cat([pooled, local], -1))  # (B, 3 * bins + 4)
        nb = self.cfg.rotation_bins
        return NetworkOutput(
            translation_patch=coarse[..., 0], translation_offset=offsets,
            rotation=out[:, :3 * nb].reshape(b, 3, nb), gripper=out[:, 3 * nb:3 * nb + 2],
            collision=out[:, 3 * nb + 2:], occupancy_patch=coarse[..., 1] if occupancy else None,
            occupancy_voxel=occ_voxel, rgb=rgb,
        )
