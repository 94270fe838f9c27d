"""The geometry prior (stages.baselines.geometry_nn.geometry_prior): the mean known albedo of
the k source patches of nearest geometry, in each target's frame; and how a batch carries it to
the model (stages.model.batch)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stages.apps.references import normal_statistics
from stages.baselines.geometry_nn import _turn_frame, geometry_prior, match, prior_sources
from stages.model.augment import ColourAugment, colour_augment
from stages.model.batch import PatchBatch, make_conditions

SIDE = 16


def _ramp_normals(direction: str) -> np.ndarray:
    """(SIDE, SIDE, 3) normals tilting along x ("x") or along y ("y"), or flat."""
    t = np.linspace(-0.8, 0.8, SIDE)
    gx, gy = np.meshgrid(t, t)
    gx, gy = {"x": (gx, 0 * gy), "y": (0 * gx, gy), "flat": (0 * gx, 0 * gy)}[direction]
    n = np.stack([gx, gy, np.ones_like(gx)], -1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def _sources():
    """Three sources: an x-ramp coloured red on its left half, a flat grey one, an x-ramp of
    uniform blue; everything known and covered."""
    normals = np.stack([_ramp_normals("x"), _ramp_normals("flat"), _ramp_normals("x")])
    albedo = np.zeros((3, SIDE, SIDE, 3), np.float32)
    albedo[0, :, : SIDE // 2] = (0.9, 0.1, 0.1)
    albedo[0, :, SIDE // 2:] = (0.1, 0.1, 0.1)
    albedo[1] = 0.5
    albedo[2] = (0.1, 0.2, 0.9)
    ones = np.ones((3, SIDE, SIDE), np.float32)
    return prior_sources(albedo, ones, normals, ones), albedo


def test_the_prior_is_the_nearest_sources_mean_turned_into_the_target_frame():
    sources, albedo = _sources()
    assert sources.albedo.shape == (12, SIDE, SIDE, 3) and sources.count == 3
    # the target is an x-ramp turned a quarter: it takes the two x-ramps in that turn
    turned = _turn_frame(np.rot90(_ramp_normals("x"), 1, axes=(0, 1)), 1)
    target = normal_statistics(turned[None], np.ones((1, SIDE, SIDE)))
    prior, weight = geometry_prior(target, sources, 2)
    assert prior.shape == (1, SIDE, SIDE, 3) and weight.shape == (1, SIDE, SIDE)
    np.testing.assert_allclose(weight, 1.0)
    assert sorted(match(target, sources.features, 2)[0].tolist()) == [3, 5]  # turn 1, 0 and 2
    expected = (np.rot90(albedo[0], 1, axes=(0, 1)) + albedo[2]) / 2
    np.testing.assert_allclose(prior[0], expected, atol=1e-6)
    assert prior[0, -1, :, 0].min() > 0.4 > prior[0, 0, :, 0].max()  # the red left half: bottom
    # k = 1 on a flat target: the flat source exactly
    flat = normal_statistics(_ramp_normals("flat")[None], np.ones((1, SIDE, SIDE)))
    prior, _ = geometry_prior(flat, sources, 1)
    np.testing.assert_allclose(prior[0], 0.5, atol=1e-6)


def test_allowed_sources_bound_the_prior_and_unknown_copies_lower_its_weight():
    sources, albedo = _sources()
    flat = normal_statistics(_ramp_normals("flat")[None], np.ones((1, SIDE, SIDE)))
    prior, _ = geometry_prior(flat, sources, 1, allowed=np.array([[False, False, True]]))
    np.testing.assert_allclose(prior[0], albedo[2], atol=1e-6)  # the flat one is not allowed
    none = match(flat, sources.features, 2, np.zeros((1, 12), bool))
    np.testing.assert_array_equal(none, [[-1, -1]])
    prior, weight = geometry_prior(flat, sources, 2, allowed=np.zeros((1, 3), bool))
    assert not prior.any() and not weight.any()
    known = np.ones((3, SIDE, SIDE), np.float32)
    known[1, :, :4] = 0  # the flat source misses its left quarter
    normals = np.stack([_ramp_normals("x"), _ramp_normals("flat"), _ramp_normals("x")])
    partly = prior_sources(albedo, known, normals, np.ones((3, SIDE, SIDE), np.float32))
    _, weight = geometry_prior(flat, partly, 1, allowed=np.array([[False, True, False]]))
    assert weight[0, :, :4].max() == 0 and weight[0, :, 4:].min() == 1
    with pytest.raises(ValueError, match="k >= 1"):
        geometry_prior(flat, sources, 0)
    with pytest.raises(ValueError, match="allowed must be"):
        match(flat, sources.features, 1, np.ones((2, 12), bool))


def _batch(prior: bool) -> PatchBatch:
    g = torch.Generator().manual_seed(0)
    b, h = 2, 8
    extra = {"prior": torch.full((b, 3, h, h), 0.25), "prior_weight": torch.ones(b, 1, h, h)}
    extra["prior_weight"][1] = 0  # the second patch has no prior
    return PatchBatch(albedo=torch.rand(b, 3, h, h, generator=g), known=torch.ones(b, 1, h, h),
                      coverage=torch.ones(b, 1, h, h), normals=torch.zeros(b, 3, h, h),
                      positions=torch.zeros(b, 3, h, h), reference=torch.rand(3, 4, 4, generator=g),
                      **(extra if prior else {}))


def test_a_batch_shows_its_prior_in_the_holes_only_and_colours_it_with_the_batch():
    batch = _batch(prior=True)
    keep = torch.ones(2, 1, 8, 8)
    keep[:, :, :4] = 0
    c = make_conditions(batch, keep)
    x = 2 * batch.albedo - 1
    assert torch.equal(c.masked_albedo[:, :, 4:], x[:, :, 4:])  # kept pixels as given
    assert torch.allclose(c.masked_albedo[0, :, :4], torch.tensor(-0.5))  # prior 0.25
    plain = make_conditions(_batch(prior=False), keep)
    assert torch.equal(c.masked_albedo[1], plain.masked_albedo[1])  # no prior: the mean fill
    moved = batch.to("cpu")
    assert torch.equal(moved.prior, batch.prior) and torch.equal(moved.prior_weight,
                                                                 batch.prior_weight)
    shifted = colour_augment(batch, torch.Generator().manual_seed(1),
                             ColourAugment(probability=1.0, invert=0.0))
    assert not torch.allclose(shifted.prior[0], batch.prior[0])  # one transform for all
    assert not shifted.prior[1].any()  # no prior stays none
    with pytest.raises(ValueError, match="prior and prior_weight come together"):
        PatchBatch(**{**batch.__dict__, "prior_weight": None})
    with pytest.raises(ValueError, match="prior must be"):
        PatchBatch(**{**batch.__dict__, "prior": batch.prior[:, :, :4]})
