"""3D noise: determinism, ranges, continuity, input checks."""

from __future__ import annotations

import numpy as np
import pytest

from stages.views.noise import cellular_noise, fbm, gradient_noise, noise_field


@pytest.fixture(scope="module")
def points() -> np.ndarray:
    return np.random.default_rng(0).uniform(-4.0, 4.0, (20000, 3))


def test_same_seed_same_values_and_generator_equals_int_seed(points):
    a = fbm(noise_field(7), points)
    b = fbm(noise_field(7), points)
    c = fbm(noise_field(np.random.default_rng(7)), points)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a, c)
    assert np.abs(a - fbm(noise_field(8), points)).mean() > 0.05


def test_gradient_noise_range_zero_on_lattice_and_continuous(points):
    field = noise_field(1)
    values = gradient_noise(field, points)
    assert values.shape == (len(points),)
    assert values.min() >= -1.0 and values.max() <= 1.0
    assert 0.15 < values.std() < 0.35
    lattice = np.array([[0.0, 0.0, 0.0], [3.0, -2.0, 5.0], [-7.0, 1.0, 0.0]])
    np.testing.assert_allclose(gradient_noise(field, lattice), 0.0, atol=1e-12)
    step = gradient_noise(field, points + 1e-4) - values
    assert np.abs(step).max() < 1e-3


def test_fbm_is_normalised_and_rejects_bad_octaves(points):
    values = fbm(noise_field(2), points, octaves=6)
    assert values.min() >= -1.0 and values.max() <= 1.0
    with pytest.raises(ValueError, match=r"octaves must be in 1\.\.16, got 0"):
        fbm(noise_field(2), points, octaves=0)


def test_cellular_distances_are_ordered_and_bounded(points):
    distances = cellular_noise(noise_field(3), points)
    assert distances.shape == (len(points), 2)
    assert np.all(distances[:, 0] <= distances[:, 1])
    assert distances[:, 0].max() <= np.sqrt(3.0)
    # A feature point lies inside each cell, so some sample is always close to one.
    assert distances[:, 0].min() < 0.05


def test_points_must_be_n_by_3():
    with pytest.raises(ValueError, match=r"points must be \(N, 3\), got \(5, 2\)"):
        gradient_noise(noise_field(0), np.zeros((5, 2)))
