"""Training masks: deterministic per generator state, the three kinds, LaMa-like coverage."""

from __future__ import annotations

import pytest
import torch

from stages.model.masks import MaskMixture, irregular_mask, sample_hidden_masks


def test_masks_are_a_function_of_the_generator_state():
    a = sample_hidden_masks(8, 32, torch.Generator().manual_seed(5))
    b = sample_hidden_masks(8, 32, torch.Generator().manual_seed(5))
    c = sample_hidden_masks(8, 32, torch.Generator().manual_seed(6))
    assert a.shape == (8, 1, 32, 32) and a.dtype == torch.float32
    assert torch.equal(a, b)
    assert not torch.equal(a, c)
    assert set(a.unique().tolist()) <= {0.0, 1.0}


def test_mixture_kinds():
    g = torch.Generator().manual_seed(0)
    full = sample_hidden_masks(4, 16, g, MaskMixture(full=1, irregular=0, none=0))
    none = sample_hidden_masks(4, 16, g, MaskMixture(full=0, irregular=0, none=1))
    irregular = sample_hidden_masks(64, 64, g, MaskMixture(full=0, irregular=1, none=0))
    assert bool((full == 1).all()) and bool((none == 0).all())
    coverage = irregular.mean(dim=(1, 2, 3))
    assert bool((coverage > 0).all()) and bool((coverage < 1).all())
    assert 0.2 < float(coverage.mean()) < 0.6  # LaMa's thick masks hide roughly a third


def test_default_mixture_proportions():
    masks = sample_hidden_masks(400, 16, torch.Generator().manual_seed(1))
    coverage = masks.mean(dim=(1, 2, 3))
    assert float((coverage == 1).float().mean()) == pytest.approx(0.25, abs=0.07)
    assert float((coverage == 0).float().mean()) == pytest.approx(0.15, abs=0.06)


def test_irregular_mask_is_connected_strokes_not_noise():
    mask = irregular_mask(64, torch.Generator().manual_seed(3), MaskMixture())
    # strokes and boxes are thick: most hidden pixels have a hidden right neighbour
    pairs = mask[:, 1:] * mask[:, :-1]
    assert float(pairs.sum() / mask[:, :-1].sum()) > 0.85


def test_bad_mixture_is_rejected():
    with pytest.raises(ValueError, match=r"must be >= 0 with a positive sum, got \(0, 0, 0\)"):
        MaskMixture(full=0, irregular=0, none=0)
