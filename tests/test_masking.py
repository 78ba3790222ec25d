"""Patch masking: the stated fraction of patches on the stated fraction of samples, reproducibly."""

import torch

from lerobot_peract3d.masking import random_patch_mask


def test_fractions_even_batch():
    g = torch.Generator().manual_seed(0)
    for _ in range(5):
        m = random_patch_mask(8, 8000, 0.8, 0.5, generator=g)
        per_sample = m.sum(1)
        assert m.shape == (8, 8000) and m.dtype == torch.bool
        assert (per_sample > 0).sum() == 4  # exactly half the samples
        assert set(per_sample.tolist()) == {0, 6400}  # exactly 80% of the patches on those


def test_expected_fraction_odd_batch_and_other_ratios():
    g = torch.Generator().manual_seed(1)
    masked = [int((random_patch_mask(3, 64, 0.25, 0.5, generator=g).sum(1) > 0).sum()) for _ in range(400)]
    assert set(masked) <= {1, 2}
    assert abs(sum(masked) / (3 * 400) - 0.5) < 0.05
    m = random_patch_mask(4, 64, 0.25, 1.0, generator=g)
    assert (m.sum(1) == 16).all()
    assert not random_patch_mask(4, 64, 0.8, 0.0, generator=g).any()


def test_seeded_and_random_positions():
    a = random_patch_mask(8, 1000, 0.8, 0.5, generator=torch.Generator().manual_seed(7))
    b = random_patch_mask(8, 1000, 0.8, 0.5, generator=torch.Generator().manual_seed(7))
    c = random_patch_mask(8, 1000, 0.8, 0.5, generator=torch.Generator().manual_seed(8))
    assert torch.equal(a, b) and not torch.equal(a, c)
    rows = a[a.any(1)]
    assert not torch.equal(rows[0], rows[1])  # each sample draws its own patches
