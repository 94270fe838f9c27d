"""The per-batch colour transform: one transform for every patch and the reference, drawn from
the step's generator, unknown pixels left at 0."""

from __future__ import annotations

import pytest
import torch

from stages.model.augment import ColourAugment, colour_augment
from tests.model.synthetic import synthetic_batch


def test_one_transform_for_every_patch_and_the_reference():
    batch = synthetic_batch(4, 16)
    out = colour_augment(batch, torch.Generator().manual_seed(3), ColourAugment(probability=1.0))
    assert not torch.equal(out.albedo, batch.albedo)
    assert float(out.albedo.min()) >= 0 and float(out.albedo.max()) <= 1
    assert torch.equal(out.albedo * (1 - batch.known), torch.zeros_like(out.albedo))
    # a per-pixel colour map shared by all patches and the reference: pixels of equal colour
    # anywhere in the batch stay equal
    colours = torch.cat([batch.albedo.permute(0, 2, 3, 1)[batch.known[:, 0] > 0],
                         batch.reference.permute(1, 2, 0).reshape(-1, 3)])
    mapped = torch.cat([out.albedo.permute(0, 2, 3, 1)[batch.known[:, 0] > 0],
                        out.reference.permute(1, 2, 0).reshape(-1, 3)])
    first = (colours - colours[0]).abs().sum(1) == 0
    assert int(first.sum()) > 1
    assert bool(((mapped[first] - mapped[0]).abs().sum(1) < 1e-6).all())
    for name in ("known", "coverage", "normals", "positions"):
        assert torch.equal(getattr(out, name), getattr(batch, name))


def test_the_transform_is_a_function_of_the_generator_and_can_be_off():
    batch = synthetic_batch(2, 16)
    settings = ColourAugment(probability=1.0)
    a = colour_augment(batch, torch.Generator().manual_seed(1), settings)
    b = colour_augment(batch, torch.Generator().manual_seed(1), settings)
    c = colour_augment(batch, torch.Generator().manual_seed(2), settings)
    assert torch.equal(a.albedo, b.albedo) and not torch.equal(a.albedo, c.albedo)
    g = torch.Generator().manual_seed(1)
    off = colour_augment(batch, g, ColourAugment(probability=0.0))
    assert off is batch
    after = torch.rand(1, generator=g)  # the same draws are consumed either way
    g = torch.Generator().manual_seed(1)
    colour_augment(batch, g, settings)
    assert torch.equal(after, torch.rand(1, generator=g))


def test_bad_ranges_are_refused():
    with pytest.raises(ValueError, match="probability and invert must be in"):
        ColourAugment(probability=1.5)
    with pytest.raises(ValueError, match="need 0 < gain low <= high"):
        ColourAugment(gain=(1.2, 0.5))
