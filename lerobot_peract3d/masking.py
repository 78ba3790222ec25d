"""The paper's patch masking: hide `ratio` of the 5^3 patches, on `sample_fraction` of a batch's samples.

Masking acts on all P^3 patches, empty or not (as MAE masks image patches regardless of content), so that a
hidden patch says nothing about whether it held points. Unmasked samples keep test-time inputs in distribution.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor


def random_patch_mask(batch_size: int, num_patches: int, ratio: float = 0.8, sample_fraction: float = 0.5,
                      generator: torch.Generator | None = None, device: torch.device | str = "cpu") -> Tensor:
    """(B, P) bool, True = hidden. Exactly round(ratio * P) patches are hidden on each chosen sample.

    The number of chosen samples is floor(f * B) plus one more with probability frac(f * B), so the expected
    fraction is exactly `sample_fraction` for any batch size (batch 1 is masked half of the time).
    """
    if not 0.0 <= ratio <= 1.0 or not 0.0 <= sample_fraction <= 1.0:
        raise ValueError(f"mask ratio and sample fraction must be in [0, 1]; got {ratio}, {sample_fraction}")
    n_hidden = int(round(ratio * num_patches))
    expected = sample_fraction * batch_size
    n_samples = math.floor(expected)
    if torch.rand((), generator=generator, device=device) < expected - n_samples:
        n_samples += 1
    chosen = torch.rand(batch_size, generator=generator, device=device).argsort()[:n_samples]  # (S,)
    # the first n_hidden patches of a random permutation per sample are hidden
    order = torch.rand(batch_size, num_patches, generator=generator, device=device).argsort(-1)  # (B, P)
    mask = torch.zeros(batch_size, num_patches, dtype=torch.bool, device=device).scatter_(1, order[:, :n_hidden], True)
    sample_on = torch.zeros(batch_size, dtype=torch.bool, device=device)
    sample_on[chosen] = True
    return mask & sample_on[:, None]
