"""Masked PSNR, SSIM and MAE: exact values on identical images, agreement with a direct per-pixel
reference computation, and mask semantics."""

from __future__ import annotations

import numpy as np
import pytest

from stages.metrics.image import masked_mae, psnr, ssim


def _pair(seed: int, shape=(12, 10, 3)) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    a = rng.random(shape)
    b = np.clip(a + rng.normal(0.0, 0.1, shape), 0.0, 1.0)
    return a, b


def _reference_ssim(a, b, mask, sigma=1.5, radius=5, c1=1e-4, c2=9e-4) -> float:
    """SSIM written out pixel by pixel: window statistics over mask pixels only."""
    h, w, channels = a.shape
    scores = []
    for i in range(h):
        for j in range(w):
            if not mask[i, j]:
                continue
            rows, cols, weights = [], [], []
            for di in range(-radius, radius + 1):
                for dj in range(-radius, radius + 1):
                    y, x = i + di, j + dj
                    if 0 <= y < h and 0 <= x < w and mask[y, x]:
                        rows.append(y)
                        cols.append(x)
                        weights.append(np.exp(-(di * di + dj * dj) / (2 * sigma * sigma)))
            g = np.array(weights) / np.sum(weights)
            for c in range(channels):
                x, y = a[rows, cols, c], b[rows, cols, c]
                mx, my = g @ x, g @ y
                vx, vy = g @ (x - mx) ** 2, g @ (y - my) ** 2
                cxy = g @ ((x - mx) * (y - my))
                scores.append(
                    (2 * mx * my + c1) * (2 * cxy + c2) / ((mx**2 + my**2 + c1) * (vx + vy + c2))
                )
    return float(np.mean(scores))


def test_identical_images_give_infinite_psnr_and_unit_ssim():
    a, _ = _pair(0, (32, 32, 3))
    mask = np.zeros((32, 32), bool)
    mask[4:20, 8:30] = True
    assert psnr(a, a) == float("inf")
    assert psnr(a, a, mask) == float("inf")
    assert ssim(a, a) == 1.0
    assert ssim(a, a, mask) == 1.0
    assert masked_mae(a, a, mask) == 0.0


def test_psnr_and_mae_match_direct_computation():
    a, b = _pair(1)
    mask = np.random.default_rng(2).random(a.shape[:2]) > 0.4
    diff = (a - b)[mask]
    assert psnr(a, b, mask) == pytest.approx(10 * np.log10(1.0 / np.mean(diff**2)), rel=1e-12)
    assert psnr(a, b) == pytest.approx(10 * np.log10(1.0 / np.mean((a - b) ** 2)), rel=1e-12)
    assert psnr(2 * a, 2 * b, mask, data_range=2.0) == pytest.approx(psnr(a, b, mask), rel=1e-12)
    assert masked_mae(a, b, mask) == pytest.approx(np.mean(np.abs(diff)), rel=1e-12)


@pytest.mark.parametrize("masked", [False, True])
def test_ssim_matches_reference_computation(masked):
    a, b = _pair(3)
    mask = np.ones(a.shape[:2], bool)
    if masked:
        mask = np.random.default_rng(4).random(a.shape[:2]) > 0.3
    expected = _reference_ssim(a, b, mask)
    assert ssim(a, b, mask if masked else None) == pytest.approx(expected, abs=1e-10)
    assert 0.0 < expected < 1.0


def test_ssim_ignores_pixels_outside_the_mask():
    a, b = _pair(5, (24, 24, 3))
    mask = np.zeros((24, 24), bool)
    mask[:, :12] = True
    b_garbage = b.copy()
    b_garbage[~mask] = np.random.default_rng(6).random((int((~mask).sum()), 3))
    assert ssim(a, b_garbage, mask) == pytest.approx(ssim(a, b, mask), abs=1e-12)
    assert psnr(a, b_garbage, mask) == pytest.approx(psnr(a, b, mask), abs=1e-12)


def test_grayscale_images_and_ordering():
    rng = np.random.default_rng(7)
    a = rng.random((20, 20))
    noisy = [np.clip(a + rng.normal(0, s, a.shape), 0, 1) for s in (0.02, 0.1, 0.3)]
    scores = [ssim(a, n) for n in noisy]
    assert scores[0] > scores[1] > scores[2]
    assert psnr(a, noisy[0]) > psnr(a, noisy[1]) > psnr(a, noisy[2])


def test_empty_mask_gives_nan():
    a, b = _pair(8)
    empty = np.zeros(a.shape[:2], bool)
    assert np.isnan(psnr(a, b, empty))
    assert np.isnan(ssim(a, b, empty))
    assert np.isnan(masked_mae(a, b, empty))


def test_bad_shapes_raise_with_guidance():
    a, b = _pair(9)
    with pytest.raises(ValueError, match=r"one shape, got \(12, 10, 3\) and \(10, 12, 3\)"):
        psnr(a, b.transpose(1, 0, 2))
    with pytest.raises(ValueError, match=r"mask must be \(H, W\) = \(12, 10\) bool"):
        ssim(a, b, np.ones((12, 10)))
    with pytest.raises(ValueError, match="not a batch"):
        masked_mae(a[None], b[None])
