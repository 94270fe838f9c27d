"""Sliced Wasserstein distance on Laplacian-pyramid patches: near zero between two samples of one
texture distribution, monotone in added noise, and blind to pixels its masks exclude."""

from __future__ import annotations

import itertools

import cv2
import numpy as np
import pytest
from scipy import ndimage

from stages.metrics.swd import laplacian_pyramid, sliced_wasserstein, swd


def _textures(seed: int, n: int, blur: float = 2.0, size: int = 64) -> list[np.ndarray]:
    """n samples of a stationary random texture: blurred colour noise around grey."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        x = ndimage.gaussian_filter(rng.standard_normal((size, size, 3)), sigma=(blur, blur, 0))
        out.append(np.clip(0.5 + 0.2 * x / x.std(), 0.0, 1.0).astype(np.float32))
    return out


def _noisy(images: list[np.ndarray], sigma: float) -> list[np.ndarray]:
    rng = np.random.default_rng(99)
    return [np.clip(im + rng.normal(0.0, sigma, im.shape), 0.0, 1.0) for im in images]


def test_laplacian_pyramid_reconstructs_the_image():
    image = _textures(0, 1, size=45)[0]
    pyramid = laplacian_pyramid(image, 4)
    assert [p.shape for p in pyramid] == [(45, 45, 3), (23, 23, 3), (12, 12, 3), (6, 6, 3)]
    rebuilt = pyramid[-1]
    for band in pyramid[-2::-1]:
        rebuilt = band + cv2.pyrUp(rebuilt, dstsize=(band.shape[1], band.shape[0]))
    np.testing.assert_allclose(rebuilt, image, atol=1e-6)


def test_two_samples_of_one_distribution_are_near_zero():
    a, b = _textures(1, 8), _textures(2, 8)
    other = _textures(3, 8, blur=5.0)
    same = swd(a, b, rng=np.random.default_rng(0), levels=3)
    different = swd(a, other, rng=np.random.default_rng(0), levels=3)
    assert same.valid.all() and same.per_level.shape == (3,)
    assert same.distance < 0.15
    assert different.distance > 5 * same.distance
    assert same.n_patches.tolist() == [[1024, 1024], [1024, 1024], [800, 800]]


def test_distance_grows_monotonically_with_added_noise():
    a, b = _textures(4, 8), _textures(5, 8)
    sigmas = [0.0, 0.03, 0.06, 0.12, 0.25]
    distances = [
        swd(a, _noisy(b, s), rng=np.random.default_rng(0), levels=3).distance for s in sigmas
    ]
    assert all(d1 < d2 for d1, d2 in itertools.pairwise(distances)), distances


def test_same_seed_gives_same_result():
    a, b = _textures(6, 3), _textures(7, 3)
    r1 = swd(a, b, rng=np.random.default_rng(11), levels=3)
    r2 = swd(a, b, rng=np.random.default_rng(11), levels=3)
    assert r1.distance == r2.distance
    np.testing.assert_array_equal(r1.per_level, r2.per_level)


def test_masks_exclude_pixels_from_every_level():
    a, b = _textures(8, 6), _textures(9, 6)
    masks = []
    spoiled = []
    for im in b:
        mask = np.ones(im.shape[:2], bool)
        mask[:, 40:] = False
        bad = im.copy()
        bad[:, 40:] = np.random.default_rng(1).random(bad[:, 40:].shape)
        masks.append(mask)
        spoiled.append(bad)
    settings = {"levels": 3, "patches_per_image": 4096, "n_projections": 64}
    clean = swd(a, b, None, masks, rng=np.random.default_rng(0), **settings)
    masked = swd(a, spoiled, None, masks, rng=np.random.default_rng(0), **settings)
    unmasked = swd(a, spoiled, rng=np.random.default_rng(0), **settings)
    # Excluded pixels cannot change a single patch, so the result is bit-identical.
    assert masked.distance == clean.distance
    assert unmasked.distance > 2 * clean.distance
    assert (masked.n_patches[:, 1] < masked.n_patches[:, 0]).all()


def test_level_without_enough_patches_is_invalid():
    a, b = _textures(10, 2), _textures(11, 2)
    thin = [np.zeros(im.shape[:2], bool) for im in b]
    for m in thin:
        m[8:56, 8:56] = True  # leaves 1156, 64 and 9 valid patch centres per level
    result = swd(a, b, None, thin, rng=np.random.default_rng(0), levels=3, min_patches=20)
    assert result.n_patches.tolist() == [[256, 256], [256, 128], [200, 18]]
    assert result.valid.tolist() == [True, True, False]
    assert np.isnan(result.per_level[2])
    assert result.distance == pytest.approx(np.mean(result.per_level[:2]))


def test_sliced_wasserstein_of_shifted_sets_is_the_projected_shift():
    rng = np.random.default_rng(0)
    points = rng.standard_normal((500, 4))
    shift = np.array([1.0, 0.0, 0.0, 0.0])
    distance = sliced_wasserstein(points, points + shift, n_projections=64, rng=rng)
    # Each projection moves every point by |u . shift|; E|u_1| over unit u in R^4 is 3 / 8.
    assert distance == pytest.approx(3 / 8, rel=0.15)
    assert sliced_wasserstein(points, points, n_projections=8, rng=rng) == 0.0


def test_bad_inputs_raise_with_guidance():
    rng = np.random.default_rng(0)
    small = [np.zeros((20, 20, 3), np.float32)]
    with pytest.raises(ValueError, match="5 px at pyramid level 2, smaller than a 7 px patch"):
        swd(small, small, rng=rng, levels=3)
    with pytest.raises(ValueError, match="one channel count, got 3 and 1"):
        swd(small, [np.zeros((20, 20, 1), np.float32)], rng=rng, levels=1)
    with pytest.raises(ValueError, match="odd"):
        swd(small, small, rng=rng, patch_size=6)
    with pytest.raises(ValueError, match=r"masks_b must have one mask per image \(1\), got 2"):
        swd(small, small, None, [np.ones((20, 20), bool)] * 2, rng=rng, levels=1)
