"""A download-free instruction encoder: hashed word tokens and a learned embedding.

PerAct embeds instructions with frozen CLIP; that needs a download and is far more than an open-drawer task
needs. Here lowercase words are hashed (zlib.crc32, stable across runs and machines) into a fixed vocabulary
and embedded with learned vectors plus learned position embeddings, so "open the top drawer" and "open the
bottom drawer" differ in the word that matters, at the position it appears.
"""

from __future__ import annotations

import re
import zlib

import torch
from torch import Tensor, nn

_WORD = re.compile(r"[a-z0-9]+")
PAD_ID = 0


def tokenize(texts: list[str], vocab_size: int = 4096, max_len: int = 16) -> tuple[Tensor, Tensor]:
    """Words -> ids (B, L) long in [1, vocab) (0 = padding) and mask (B, L) bool (True = a real token)."""
    ids = torch.zeros(len(texts), max_len, dtype=torch.long)
    for row, text in enumerate(texts):
        words = _WORD.findall(str(text).lower())[:max_len]
        for col, word in enumerate(words):
            ids[row, col] = 1 + zlib.crc32(word.encode("utf-8")) % (vocab_size - 1)
    return ids, ids != PAD_ID


class TextEncoder(nn.Module):
    """list[str] -> token embeddings (B, L, dim) and their mask (B, L)."""

    def __init__(self, dim: int, vocab_size: int, max_len: int):
        super().__init__()
        self.vocab_size, self.max_len = vocab_size, max_len
        self.embed = nn.Embedding(vocab_size, dim)
        self.pos = nn.Parameter(torch.randn(max_len, dim) * 0.02)
        self.norm = nn.LayerNorm(dim)

    def forward(self, texts: list[str], device: torch.device | str) -> tuple[Tensor, Tensor]:
        ids, mask = tokenize(texts, self.vocab_size, self.max_len)
        ids, mask = ids.to(device), mask.to(device)
        return self.norm(self.embed(ids) + self.pos), mask  # (B, L, dim), (B, L)
