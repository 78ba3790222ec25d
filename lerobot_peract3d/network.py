"""PerceiverIO for PerAct with masked 3D reconstruction, shaped for CPU speed, in four stages:

encode -> query_latents -> local -> heads.

- encode: patchify = one linear map of each 5^3 x 10 patch (what PerAct's 5^3 stride-5 conv computes), applied
  only to the patches that hold points and are not masked; proprio is added to every token (PerAct tiles it over
  its voxels); 64 x 64 latents cross-attend to the tokens, the proprio token and the language tokens (1 head),
  then 6 self-attention layers (8 heads).
- query_latents: an MAE-style single-head cross-attention of one query per patch (all P^3 = 8000) over the latents,
  query = positional embedding + proprio + content (the patch's own token if visible, `mask_token` if masked,
  `empty_token` if visible but empty). Every map of the query that is needed at all patches is linear, so the
  (B, P^3, d) query tensor is never built. It gives the occupancy logit of every patch and, at the patches that
  need it, a refined feature for the per-voxel reconstruction heads (occupancy, RGB).
- local: the translation decoder, a small FiLM-conditioned 3D conv U-Net over
  the 20^3 patch grid, fed with each patch's voxel content (occupancy + RGB of its 125 voxels, no absolute
  coordinates) and a readout of the decoded latents (`local_readout_dim` wide). Its weights are shared over the
  grid and its receptive field is +-6 patches (+-30 cm), so "a handle here means a pre-grasp two patches out" is
  one kernel, reused at every pose: the role of PerAct's convolutional upsampler, at ~1/100 of its cost. It has no
  per-patch learned bias. A patch's in-patch offsets and its local feature come from an MLP over the U-Net's
  feature there plus a skip of the voxel content of its neighbour patches (+-local_skip_radius): sub-patch
  precision from the handle's own voxels.
- heads: translation log p(voxel) = log_softmax over patches + log_softmax over the patch's 125 offsets, a
  proper distribution over all 10^6 voxels whose cross-entropy needs offsets at the target patch only. At
  inference offsets are computed at the `top_patches` most likely patches (all of them when None, e.g. for
  pictures), and the most likely of their voxels is picked once (`NetworkOutput.best_candidate`; decoding.py
  turns it into the action). Rotation (3 x 72), gripper and collision logits come from an MLP over the pooled latents, proprio
  and language, the local feature at the next position's patch (the target's in training, the chosen one at
  inference) and a global max-pool of the local decoder's conv features (as PerAct's heads read).
Attention dropout applies in the encoder and latent layers; the decoder's (B, 8000, 64) attention map is left
undropped (sampling that mask alone cost ~15% of a CPU training step).
Sizes: B batch, V occupied patches in the batch, N visible tokens per sample (padded), L language tokens,
K patches per sample with offsets, n = patches per axis (P^3 = n^3), c local channels.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lerobot_peract3d import schema
from lerobot_peract3d.text import TextEncoder
from lerobot_peract3d.voxelizer import (
    CONTENT_CHANNELS, CONTENT_FEATURES, NUM_FEATURES, OCCUPANCY_CHANNEL, STORED_FEATURES, voxel_coordinates,
)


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
    local_channels: int
    local_coarse_channels: int
    local_hidden_dim: int
    local_skip_radius: int
    local_readout_dim: int | None  # None: local_channels
    mask_scope: str  # "encoder": the local decoder also sees the patches hidden from the encoder

    @classmethod
    def from_policy_config(cls, config, rotation_bins: int, proprio_dim: int = schema.PROPRIO_DIM) -> "NetworkConfig":
        """Sizes from a PerAct3DConfig (the policy config names the grid and patch `voxel_size`, `patch_size`)."""
        shared = {f.name: getattr(config, f.name) for f in fields(cls)
                  if f.name not in ("grid", "patch", "rotation_bins", "proprio_dim")}
        return cls(grid=config.voxel_size, patch=config.patch_size, rotation_bins=rotation_bins,
                   proprio_dim=proprio_dim, **shared)


@dataclass
class NetworkOutput:
    """The action outputs are None from `reconstruction` (pretraining's pass)."""

    translation_patch: Tensor  # (B, P^3) patch logits
    translation_offset: Tensor  # (B, p^3) at a given `offset_patch`, else (B, K, p^3) at `offset_patches`
    rotation: Tensor  # (B, 3, bins)
    gripper: Tensor  # (B, 2)
    collision: Tensor  # (B, 2)
    occupancy_patch: Tensor | None  # (B, P^3) logits, when asked for
    occupancy_voxel: Tensor | None  # (R, p^3) logits for the requested patch rows
    rgb: Tensor | None  # (R, p^3, 3) in (-1, 1) for the requested patch rows
    offset_patches: Tensor | None = None  # (B, K) patches the offsets were computed at (None: one given patch)
    candidate_log_probs: Tensor | None = None  # (B, K, p^3) log p(voxel) at the candidate patches' voxels
    best_candidate: Tensor | None = None  # (B,) the most likely of them, an index into the flattened K p^3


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


@dataclass
class NetworkInput:
    """A voxelized batch as the network reads it: the occupied (or, for `reconstruct`, every) patches' rows."""

    patch_features: Tensor  # (V, p^3, 7) stored voxel features (voxelizer.STORED_FEATURES)
    patch_sample: Tensor  # (V,) sample of each row, rows sorted by sample
    patch_id: Tensor  # (V,) patch of each row, in [0, P^3)
    visible: Tensor  # (V,) bool: rows the encoder sees (occupied and not hidden)
    hidden: Tensor | None  # (B, P^3) bool: patches hidden by masking, or None
    proprio: Tensor  # (B, schema.PROPRIO_DIM)
    texts: list[str]  # B instructions


@dataclass
class Encoded:
    """What the encoder hands the decoders."""

    z: Tensor  # (B, L_lat, dl) latents
    tok: Tensor  # (Nv, d) tokens of the visible occupied patches, rows sorted by sample
    rows: Tensor  # (Nv,) their rows among the V occupied patches
    prop: Tensor  # (B, 1, d) proprio embedding
    cond: Tensor  # (B, 2 dl + 2 d) pooled latents (mean, max), proprio, pooled language


@dataclass
class Decoded:
    """The patch queries' attention over the latents, in factorized form (see `query_latents`)."""

    attn: Tensor  # (B, P^3, L_lat)
    values_out: Tensor  # (B, L_lat, d) values already mapped to the query space by dec_out
    contents: Tensor  # (2 + Nv, d) query contents: empty token, mask token, visible tokens
    content_row: Tensor  # (B, P^3) the row of `contents` each patch's query holds
    occupancy_logits: Tensor | None  # (B, P^3) patch occupancy, linear in the query (None: not asked for)


@dataclass
class TranslationDecoding:
    """The local decoder's output: what the heads read."""

    patch_logits: Tensor  # (B, P^3) translation logit of every patch
    pooled: Tensor  # (B, c) global max-pool of the conv features, for the rotation/gripper/collision MLP
    features: Callable[[Tensor], Tensor]  # patches (B, K) -> local features (B, K, hidden)


class LocalDecoder(nn.Module):
    """Translation decoder with weights shared over the patch grid (see the module docstring).

    Shift-equivariant by construction in its inputs: shifting the content and readout grids by k whole patches
    shifts `patch_logits` and `features` by k patches, away from the borders (zero padding).
    """

    def __init__(self, cfg: NetworkConfig, cond_dim: int):
        super().__init__()
        p3, c, cc = cfg.patch**3, cfg.local_channels, cfg.local_coarse_channels
        readout_dim = cfg.local_readout_dim or c
        self.n = cfg.grid // cfg.patch
        self.content_embed = nn.Linear(p3 * CONTENT_FEATURES, c, bias=False)  # RGB + occupancy of a patch's voxels
        self.readout = nn.Linear(cfg.token_dim, readout_dim)  # readout of the decoded latents
        self.stem = nn.Conv3d(c + readout_dim + 2, c, 1)  # + 2 flags: visible-occupied, hidden
        self.down = nn.Conv3d(c, cc, 3, stride=2, padding=1)  # n^3 -> (n/2)^3: 10 cm cells
        self.mid = nn.ModuleList(nn.Conv3d(cc, cc, 3, padding=1) for _ in range(2))
        self.up = nn.Conv3d(cc, c, 1)
        self.fine = nn.Conv3d(c, c, 3, padding=1)
        self.film_sizes = [cc, cc, cc, c]  # down, mid x2, fine
        self.film = nn.Linear(cond_dim, 2 * sum(self.film_sizes))
        nn.init.zeros_(self.film.weight)
        nn.init.zeros_(self.film.bias)  # start as plain convolutions
        self.logit = nn.Conv3d(c, 1, 1)
        radius = cfg.local_skip_radius
        self.offset_mlp = nn.Sequential(nn.Linear(((2 * radius + 1) ** 3 + 1) * c, cfg.local_hidden_dim), nn.GELU())
        # (P^3, (2r+1)^3) ids of each patch's neighbours within +-r patches; outside the grid -> P^3 (a zero row)
        n = self.n
        ijk = torch.stack(torch.meshgrid(*[torch.arange(n)] * 3, indexing="ij"), -1).reshape(-1, 1, 3)
        step = torch.stack(torch.meshgrid(*[torch.arange(-radius, radius + 1)] * 3, indexing="ij"), -1).reshape(1, -1, 3)
        nb = ijk + step  # (P^3, 27, 3)
        inside = ((nb >= 0) & (nb < n)).all(-1)
        ids = (nb[..., 0] * n + nb[..., 1]) * n + nb[..., 2]
        self.register_buffer("neighbours", torch.where(inside, ids, n**3), persistent=False)

    def grid(self, x: Tensor) -> Tensor:
        """(B, P^3, C) patch-id order -> (B, C, n, n, n)."""
        return x.transpose(1, 2).reshape(x.shape[0], x.shape[2], self.n, self.n, self.n)

    def forward(self, emb: Tensor, readout: Tensor, flags: Tensor, cond: Tensor) -> tuple[Tensor, Tensor]:
        """emb (B, P^3, c) content embedding (`content_embed` of the voxels' occupancy + RGB, 0 where empty or
        hidden), readout (B, P^3, r) `readout` of the decoded latents, flags (B, P^3, 2), cond (B, cond_dim) ->
        patch logits (B, P^3), features (B, P^3, c)."""
        # the 1x1x1 stem as a linear map in patch-id order: the grid transpose then moves c channels, not 2c + 2
        stem = self.stem.weight.flatten(1)  # (c, c + r + 2)
        x = F.linear(torch.cat([emb, readout, flags], -1), stem, self.stem.bias)  # (B, P^3, c)
        x = self.grid(x).contiguous()  # (B, c, n, n, n)
        films = iter(self._films(cond))

        def act(y: Tensor) -> Tensor:
            gamma, beta = next(films)
            return F.gelu(y * (1 + gamma) + beta)

        y = act(self.down(x))  # (B, cc, n/2, n/2, n/2)
        for conv in self.mid:
            y = act(conv(y)) + y
        # the 1x1x1 `up` commutes with nearest upsampling: applied at (n/2)^3, 8x fewer cells
        y = x + F.interpolate(self.up(y), size=x.shape[-3:], mode="nearest")  # (B, c, n, n, n)
        y = act(self.fine(y)) + y
        logits = self.logit(y).flatten(1)  # (B, P^3)
        return logits, y.flatten(2).transpose(1, 2)

    def _films(self, cond: Tensor) -> list[tuple[Tensor, Tensor]]:
        """Per-layer (gamma, beta), each (B, C, 1, 1, 1), from the instruction, proprio and pooled scene."""
        parts = self.film(cond).split([2 * s for s in self.film_sizes], -1)
        return [tuple(p[..., None, None, None].chunk(2, 1)) for p in parts]

    def patch_features(self, features: Tensor, emb: Tensor, patches: Tensor) -> Tensor:
        """features, emb (B, P^3, c), patches (B, K) -> local features (B, K, hidden): the U-Net feature at
        the patch and the voxel content of its neighbours within +-local_skip_radius patches."""
        b, k = patches.shape
        rows = torch.arange(b, device=patches.device)[:, None]
        padded = torch.cat([emb, emb.new_zeros(b, 1, emb.shape[-1])], 1)  # (B, P^3 + 1, c)
        nb = padded[rows[..., None], self.neighbours[patches]]  # (B, K, (2r+1)^3, c)
        return self.offset_mlp(torch.cat([features[rows, patches], nb.flatten(2)], -1))  # (B, K, hidden)


class PerAct3DNetwork(nn.Module):
    def __init__(self, cfg: NetworkConfig):
        super().__init__()
        self.cfg = cfg
        p3 = cfg.patch**3
        self.num_patches = (cfg.grid // cfg.patch) ** 3
        d, dl, dh = cfg.token_dim, cfg.latent_dim, cfg.decoder_dim_head
        cond_dim = 2 * dl + 2 * d
        # encode
        self.patch_embed = nn.Linear(p3 * NUM_FEATURES, d)  # == PerAct's 5^3 stride-5 conv on one patch
        in_patch, patch_shift = voxel_coordinates(cfg.grid, cfg.patch)  # (p^3, 3), (P^3, 3); not saved
        self.register_buffer("voxel_in_patch", in_patch, persistent=False)
        self.register_buffer("patch_shift", patch_shift, persistent=False)
        self.patch_pos = nn.Parameter(torch.randn(self.num_patches, d) * 0.02)  # (P^3, d)
        self.proprio_embed = nn.Linear(cfg.proprio_dim, d)
        self.text = TextEncoder(d, cfg.text_vocab_size, cfg.text_max_len)
        self.input_dropout = nn.Dropout(cfg.input_dropout)
        self.latents = nn.Parameter(torch.randn(cfg.num_latents, dl) * 0.02)  # (L_lat, dl)
        self.encoder = Block(dl, d, cfg.cross_heads, cfg.cross_dim_head, cfg.attn_dropout)
        self.layers = nn.ModuleList(Block(dl, dl, cfg.self_heads, cfg.self_dim_head, cfg.attn_dropout)
                                    for _ in range(cfg.self_attn_layers))
        # query_latents: single-head cross-attention of patch queries over the latents, written out so the occupancy
        # logits never materialize the (B, P^3, d) attention output
        self.mask_token = nn.Parameter(torch.randn(d) * 0.02)
        self.empty_token = nn.Parameter(torch.randn(d) * 0.02)
        self.dec_norm_kv = nn.LayerNorm(dl)
        self.dec_q = nn.Linear(d, dh, bias=False)
        self.dec_kv = nn.Linear(dl, 2 * dh, bias=False)
        self.dec_out = nn.Linear(dh, d)
        self.coarse_head = nn.Linear(d, 1)  # occupancy logit of a patch
        # plus a per-sample linear scorer of the queries made from the pooled scene + instruction, at the cost of
        # one (B, P^3, d) bmm
        self.coarse_dynamic = nn.Linear(cond_dim, d)
        self.fine_mlp = FeedForward(d, cfg.decoder_ff_mult)
        self.fine_norm = nn.LayerNorm(d)
        self.occupancy_head = nn.Linear(d, p3)
        self.rgb_head = nn.Linear(d, p3 * 3)
        self.local_decoder = LocalDecoder(cfg, cond_dim)
        # heads
        self.offset_head = nn.Linear(cfg.local_hidden_dim, p3)
        self.action_mlp = nn.Sequential(
            nn.Linear(cond_dim + cfg.local_hidden_dim + cfg.local_channels, cfg.head_hidden_dim), nn.GELU(),
            nn.Linear(cfg.head_hidden_dim, cfg.head_hidden_dim), nn.GELU(),
            nn.Linear(cfg.head_hidden_dim, 3 * cfg.rotation_bins + 4),
        )

    def forward(self, x: NetworkInput, *, offset_patch: Tensor | None = None, top_patches: int | None = None,
                occupancy: bool = False, recon_rows: Tensor | None = None) -> NetworkOutput:
        """offset_patch (B,): the one patch per sample to compute translation offsets at (training: the target's);
        None computes them at the `top_patches` most likely patches (None: at every patch). occupancy: also
        return patch occupancy logits. recon_rows (R,): rows of x's V rows to return per-voxel occupancy and RGB
        for (sorted by sample)."""
        enc = self.encode(x)
        dec = self.query_latents(enc, x.patch_sample, x.patch_id, x.hidden, occupancy)
        loc = self.local(enc, dec, x.patch_features, x.patch_sample, x.patch_id)
        return self.heads(enc, dec, loc, x.patch_sample, x.patch_id, offset_patch, top_patches, recon_rows)

    def encode(self, x: NetworkInput) -> Encoded:
        """Visible occupied patches + proprio + language -> latents."""
        patch_features, proprio = x.patch_features, x.proprio
        b, dev = proprio.shape[0], proprio.device
        d = self.cfg.token_dim
        rows = x.visible.nonzero().flatten()  # (Nv,) sorted by sample
        patch_sample, patch_id, texts = x.patch_sample, x.patch_id, x.texts
        s, pid = patch_sample[rows], patch_id[rows]
        seen = patch_features if rows.numel() == patch_features.shape[0] else patch_features[rows]  # no copy if all
        tok = self.embed_patches(seen, pid)  # (Nv, d) content of each visible patch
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
        z = self.encoder(self.latents.expand(b, -1, -1), tokens, key_mask)  # (B, L_lat, dl)
        for layer in self.layers:
            z = layer(z)
        lang_pool = (lang * lang_mask[..., None]).sum(1) / lang_mask.sum(1, keepdim=True).clamp(min=1)  # (B, d)
        cond = torch.cat([z.mean(1), z.amax(1), prop[:, 0], lang_pool], -1)  # (B, 2 dl + 2 d)
        return Encoded(z=z, tok=tok, rows=rows, prop=prop, cond=cond)

    def embed_patches(self, features: Tensor, patch_id: Tensor) -> Tensor:
        """features (N, p^3, 7), patch_id (N,) -> (N, d): `patch_embed` of all 10 of PerAct's channels. The index
        coordinates are affine in the patch's position, so their term is W_c . in_patch + (sum_v W_c) . shift:
        exact, and 30% less of the embedding's matmul and of the voxelizer's writes."""
        w = self.patch_embed.weight.view(-1, self.cfg.patch**3, NUM_FEATURES)  # (d, p^3, 10)
        w_stored, w_coord = w[..., :STORED_FEATURES], w[..., STORED_FEATURES:]  # (d, p^3, 7), (d, p^3, 3)
        tok = F.linear(features.flatten(1), w_stored.reshape(w.shape[0], -1), self.patch_embed.bias)  # (N, d)
        coord_bias = torch.einsum("dvc,vc->d", w_coord, self.voxel_in_patch)  # (d,)
        return tok + F.linear(self.patch_shift[patch_id], w_coord.sum(1), coord_bias)

    def query_latents(self, enc: Encoded, patch_sample: Tensor, patch_id: Tensor, hidden: Tensor | None,
               occupancy: bool) -> Decoded:
        """Every patch's query attends to the latents; with `occupancy`, the occupancy logit of every patch.

        A query is q = pos + content + proprio, content one of: empty token, mask token, a visible patch's own
        token. Every map of q used for all patches is linear, so it splits into a batch-independent map of the
        positions plus a small table of mapped contents: the (B, P^3, d) query tensor is never built.
        """
        b, n, d = enc.prop.shape[0], self.num_patches, self.cfg.token_dim
        dev, prop = enc.prop.device, enc.prop
        s, pid = patch_sample[enc.rows], patch_id[enc.rows]
        contents = torch.cat([self.empty_token[None], self.mask_token[None], enc.tok], 0)  # (2 + Nv, d)
        content_row = hidden.long() if hidden is not None else torch.zeros(b, n, dtype=torch.long, device=dev)
        content_row = content_row.index_put((s, pid), torch.arange(enc.rows.numel(), device=dev) + 2)  # (B, P^3)
        k, v = self.dec_kv(self.dec_norm_kv(enc.z)).chunk(2, -1)  # (B, L_lat, dh) each
        # queries carry the proprio too (PerAct's decoder skip-connects its proprio-tiled input features)
        qp = self.dec_q(contents)[content_row] + self.dec_q(self.patch_pos) + self.dec_q(prop)  # (B, P^3, dh)
        # the 1/sqrt(dh) scale goes on the (B, dh, L_lat) keys, not on the (B, P^3, L_lat) logits
        attn = torch.softmax(qp @ (k.transpose(1, 2) * k.shape[-1] ** -0.5), -1)  # (B, P^3, L_lat)
        values_out = v @ self.dec_out.weight.T  # (B, L_lat, d): values already mapped to the query space
        logits = None
        if occupancy:
            # occupancy = head(q + attn @ values_out + out_bias) + q . dynamic(cond)
            w_head = self.coarse_head.weight  # (1, d)
            w_dyn = self.coarse_dynamic(enc.cond).reshape(b, d, 1) * d**-0.5  # (B, d, 1) per-sample scorer
            dyn_contents = (contents @ w_dyn).gather(1, content_row[..., None])  # (B, P^3, 1)
            logits = (F.linear(contents, w_head)[content_row] + self.coarse_head(self.patch_pos)  # head(q)
                      + attn @ (values_out @ w_head.T) + self.dec_out.bias @ w_head.T  # head(attention output)
                      + dyn_contents + self.patch_pos @ w_dyn  # q . dynamic, content and position parts
                      + F.linear(prop, w_head) + prop @ w_dyn)[..., 0]  # (B, P^3); the proprio part of q
        return Decoded(attn=attn, values_out=values_out, contents=contents, content_row=content_row,
                       occupancy_logits=logits)

    def local(self, enc: Encoded, dec: Decoded, patch_features: Tensor, patch_sample: Tensor,
              patch_id: Tensor) -> TranslationDecoding:
        """Translation patch logits, pooled features and a local-feature function, from the local decoder."""
        b, dev = enc.prop.shape[0], enc.prop.device
        ld = self.local_decoder
        # the patches whose content the local decoder sees: those the encoder saw, or every occupied one (all the
        # rows in training and select_action; `reconstruct` also passes empty rows)
        rows = enc.rows
        if self.cfg.mask_scope == "encoder":
            rows = (patch_features[..., OCCUPANCY_CHANNEL] > 0).any(-1).nonzero().flatten()  # (Nr,) rows holding points
        content = patch_features[..., CONTENT_CHANNELS]  # (V, p^3, 4) RGB + occupancy, no coordinates (a view)
        seen_content = (content if rows.numel() == content.shape[0] else content[rows]).flatten(1)  # (Nr, p^3 * 4)
        emb = torch.zeros(b, self.num_patches, self.cfg.local_channels, device=dev, dtype=enc.tok.dtype)
        emb[patch_sample[rows], patch_id[rows]] = ld.content_embed(seen_content)  # (B, P^3, c)
        seen = torch.zeros(b, self.num_patches, device=dev, dtype=emb.dtype)
        seen[patch_sample[rows], patch_id[rows]] = 1.0
        flags = torch.stack([seen, (dec.content_row == 1).to(emb.dtype)], -1)  # (B, P^3, 2) content seen, hidden
        # readout(attn @ values_out + out_bias) without building the (B, P^3, d) attention output
        readout = dec.attn @ (dec.values_out @ ld.readout.weight.T) + ld.readout(self.dec_out.bias)  # (B, P^3, r)
        patch_logits, feats = ld(emb, readout, flags, enc.cond)  # (B, P^3), (B, P^3, c)
        return TranslationDecoding(patch_logits=patch_logits, pooled=feats.amax(1),
                                   features=lambda patches: ld.patch_features(feats, emb, patches))

    def heads(self, enc: Encoded, dec: Decoded, loc: TranslationDecoding, patch_sample: Tensor, patch_id: Tensor,
              offset_patch: Tensor | None, top_patches: int | None, recon_rows: Tensor | None) -> NetworkOutput:
        """In-patch offsets at the target patch (training) or the candidates (inference); reconstruction of the
        requested rows; rotation, gripper and collision from the pooled and local features."""
        b, dev = enc.prop.shape[0], enc.prop.device
        if offset_patch is not None:  # training: teacher forcing at the target's patch
            local = loc.features(offset_patch[:, None])[:, 0]  # (B, hidden)
            offsets, candidates, lp, best = self.offset_head(local), None, None, None  # (B, p^3)
        else:
            k = self.num_patches if top_patches is None else min(top_patches, self.num_patches)
            candidates = (loc.patch_logits.topk(k, -1).indices if k < self.num_patches
                          else torch.arange(k, device=dev).expand(b, k))  # (B, K)
            h = loc.features(candidates)  # (B, K, hidden)
            offsets = self.offset_head(h)  # (B, K, p^3)
            lp = loc.patch_logits.log_softmax(-1).gather(1, candidates)[..., None] + offsets.log_softmax(-1)
            best = lp.flatten(1).argmax(-1)  # (B,) in [0, K p^3)
            local = h[torch.arange(b, device=dev), best // offsets.shape[-1]]  # (B, hidden)
        occ_voxel = rgb = None
        if recon_rows is not None:
            occ_voxel, rgb = self.reconstruct_rows(enc, dec, patch_sample[recon_rows], patch_id[recon_rows])
        out = self.action_mlp(torch.cat([enc.cond, local, loc.pooled], -1))  # (B, 3 * bins + 4)
        nb = self.cfg.rotation_bins
        return NetworkOutput(
            translation_patch=loc.patch_logits, translation_offset=offsets,
            rotation=out[:, :3 * nb].reshape(b, 3, nb), gripper=out[:, 3 * nb:3 * nb + 2],
            collision=out[:, 3 * nb + 2:], occupancy_patch=dec.occupancy_logits,
            occupancy_voxel=occ_voxel, rgb=rgb, offset_patches=candidates, candidate_log_probs=lp,
            best_candidate=best,
        )

    def reconstruction(self, x: NetworkInput, recon_rows: Tensor) -> NetworkOutput:
        """Pretraining's pass: the encoder, the patch queries and the per-voxel reconstruction of `recon_rows`;
        no local decoder and no action heads (their outputs are None)."""
        enc = self.encode(x)
        dec = self.query_latents(enc, x.patch_sample, x.patch_id, x.hidden, True)
        occ_voxel, rgb = self.reconstruct_rows(enc, dec, x.patch_sample[recon_rows], x.patch_id[recon_rows])
        return NetworkOutput(translation_patch=None, translation_offset=None, rotation=None, gripper=None,
                             collision=None, occupancy_patch=dec.occupancy_logits, occupancy_voxel=occ_voxel, rgb=rgb)

    def reconstruct_rows(self, enc: Encoded, dec: Decoded, samples: Tensor, patches: Tensor) -> tuple[Tensor, Tensor]:
        """Occupancy logits (R, p^3) and RGB (R, p^3, 3) in (-1, 1) of the given (sample, patch) rows."""
        features = self.refined_features(enc, dec, samples, patches)  # (R, d)
        return self.occupancy_head(features), torch.tanh(self.rgb_head(features)).reshape(-1, self.cfg.patch**3, 3)

    def refined_features(self, enc: Encoded, dec: Decoded, samples: Tensor, patches: Tensor) -> Tensor:
        """Decoded + refined features (R, d) of the given (sample, patch) rows, sorted by sample: the input of the
        per-voxel reconstruction heads."""
        b = enc.prop.shape[0]
        slots, _, r_max = _pack(samples, b)
        a = torch.zeros(b, r_max, dec.attn.shape[-1], device=dec.attn.device, dtype=dec.attn.dtype)
        a[samples, slots] = dec.attn[samples, patches]
        y = (dec.contents[dec.content_row[samples, patches]] + self.patch_pos[patches] + enc.prop[samples, 0]
             + (a @ dec.values_out)[samples, slots] + self.dec_out.bias)  # (R, d)
        return self.fine_norm(y + self.fine_mlp(y))
