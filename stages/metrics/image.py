"""Masked full-reference image metrics: PSNR, SSIM and mean absolute error.

Images are (H, W) or (H, W, C) float, linear colour in [0, 1] (any common range works through
`data_range`); a mask (H, W) bool selects the pixels that count. Without a mask every pixel counts.
A mask that selects nothing gives NaN (a degenerate case the caller filters), never an exception.

SSIM follows Wang, Bovik, Sheikh and Simoncelli, "Image quality assessment: from error visibility
to structural similarity" (IEEE TIP 2004): an 11 x 11 Gaussian window with sigma 1.5 and
K1 = 0.01, K2 = 0.03. Restricted to a mask, the local statistics at a pixel are weighted by the
window over *mask pixels only* (normalised convolution), so unmasked pixels never influence the
score; the index is averaged over mask pixels and channels. Pixels beyond the image border count as
unmasked, so with a full mask the border windows are renormalised rather than zero-padded.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage


def psnr(
    a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None, *, data_range: float = 1.0
) -> float:
    """Peak signal-to-noise ratio in dB over mask pixels and all channels.

    a, b : (H, W) or (H, W, C) float, same shape
    mask : (H, W) bool or None (all pixels)
    Returns 10 log10(data_range^2 / MSE); inf for identical pixels, NaN for an empty mask.
    """
    a, b, mask = _check_pair(a, b, mask)
    if not mask.any():
        return float("nan")
    mse = float(np.mean((a[mask] - b[mask]) ** 2))
    if mse == 0.0:
        return float("inf")
    return float(10.0 * np.log10(data_range**2 / mse))


def ssim(
    a: np.ndarray,
    b: np.ndarray,
    mask: np.ndarray | None = None,
    *,
    data_range: float = 1.0,
    sigma: float = 1.5,
    radius: int = 5,
    k1: float = 0.01,
    k2: float = 0.03,
) -> float:
    """Mean structural similarity over mask pixels and channels (see the module docstring).

    a, b   : (H, W) or (H, W, C) float, same shape
    mask   : (H, W) bool or None (all pixels)
    sigma  : Gaussian window standard deviation in pixels
    radius : window half-width in pixels (window side 2 * radius + 1)
    Returns a value in [-1, 1]: exactly 1 for identical images, NaN for an empty mask.
    """
    a, b, mask = _check_pair(a, b, mask)
    if not mask.any():
        return float("nan")
    c1, c2 = (k1 * data_range) ** 2, (k2 * data_range) ** 2
    m = mask[:, :, None].astype(np.float64)

    # 1. Window-weighted sums over mask pixels: weight, then first and second moments.
    weight = _window_sum(m, sigma, radius)
    weight = np.where(mask[:, :, None], weight, 1.0)  # only mask pixels are scored
    mu_a = _window_sum(m * a, sigma, radius) / weight
    mu_b = _window_sum(m * b, sigma, radius) / weight
    var_a = _window_sum(m * a * a, sigma, radius) / weight - mu_a * mu_a
    var_b = _window_sum(m * b * b, sigma, radius) / weight - mu_b * mu_b
    cov = _window_sum(m * a * b, sigma, radius) / weight - mu_a * mu_b

    # 2. The SSIM index per pixel and channel, averaged over mask pixels.
    index = ((2.0 * mu_a * mu_b + c1) * (2.0 * cov + c2)) / (
        (mu_a * mu_a + mu_b * mu_b + c1) * (var_a + var_b + c2)
    )
    return float(np.mean(index[mask]))


def masked_mae(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Mean absolute error over mask pixels and all channels.

    a, b : (H, W) or (H, W, C) float, same shape
    mask : (H, W) bool or None (all pixels)
    Returns mean |a - b|; NaN for an empty mask.
    """
    a, b, mask = _check_pair(a, b, mask)
    if not mask.any():
        return float("nan")
    return float(np.mean(np.abs(a[mask] - b[mask])))


def _check_pair(
    a: np.ndarray, b: np.ndarray, mask: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Convert to (H, W, C) float64 images and an (H, W) bool mask, checking shapes."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.shape != b.shape:
        raise ValueError(f"images must have one shape, got {a.shape} and {b.shape}")
    if a.ndim == 2:
        a, b = a[:, :, None], b[:, :, None]
    if a.ndim != 3:
        raise ValueError(
            f"images must be (H, W) or (H, W, C), got {a.shape}: pass one image, not a batch"
        )
    if mask is None:
        return a, b, np.ones(a.shape[:2], dtype=bool)
    mask = np.asarray(mask)
    if mask.shape != a.shape[:2] or mask.dtype != bool:
        raise ValueError(
            f"mask must be (H, W) = {a.shape[:2]} bool, got {mask.shape} {mask.dtype}: "
            "pass a boolean array such as alpha > 0"
        )
    return a, b, mask


def _window_sum(x: np.ndarray, sigma: float, radius: int) -> np.ndarray:
    """(H, W, C) -> (H, W, C): correlation with a separable Gaussian window, zeros outside."""
    offsets = np.arange(-radius, radius + 1, dtype=np.float64)
    kernel = np.exp(-0.5 * (offsets / sigma) ** 2)
    kernel /= kernel.sum()
    x = ndimage.correlate1d(x, kernel, axis=0, mode="constant", cval=0.0)
    return ndimage.correlate1d(x, kernel, axis=1, mode="constant", cval=0.0)
