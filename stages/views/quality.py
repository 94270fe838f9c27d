"""View-quality score: coverage, contrast and sharpness of a generated view, combined into one
score in [0, 1], and the threshold that drops bad views.

Each part is mapped to [0, 1] by a saturating curve with a documented reference value (a part at
its reference scores 1 - 1/e, about 0.63, except coverage, which is linear up to its reference);
the score is their geometric mean, so one failing part fails the view. Contrast and sharpness are
measured on sRGB-encoded luminance (closer to what a viewer or an aesthetic model sees).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.ndimage

from stages.io.images import linear_to_srgb
from stages.views.colour import luminance


class ViewQuality(NamedTuple):
    """Quality of one view; every field in [0, 1] except the raw measures.

    coverage   : mask fraction of the image, scored linearly up to `full_coverage`
    contrast   : standard deviation of sRGB luminance over the mask, raw
    sharpness  : variance of the Laplacian of sRGB luminance over the eroded mask, raw
    parts      : (3,) float64 scores of coverage, contrast, sharpness in [0, 1]
    score      : geometric mean of the parts, [0, 1]
    """

    coverage: float
    contrast: float
    sharpness: float
    parts: np.ndarray
    score: float


def view_quality(
    image: np.ndarray,
    mask: np.ndarray,
    *,
    full_coverage: float = 0.15,
    contrast_reference: float = 0.05,
    sharpness_reference: float = 1e-3,
) -> ViewQuality:
    """Score one view.

    image               : (H, W, 3) float linear RGB in [0, 1]
    mask                : (H, W) bool, object pixels
    full_coverage       : mask fraction that scores 1 (less scores proportionally)
    contrast_reference  : luminance standard deviation scoring 1 - 1/e
    sharpness_reference : Laplacian variance scoring 1 - 1/e (silhouette edges excluded)
    returns ViewQuality
    """
    image = np.asarray(image, dtype=np.float32)
    mask = np.asarray(mask, dtype=bool)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image must be (H, W, 3) linear RGB, got {image.shape}")
    if mask.shape != image.shape[:2]:
        raise ValueError(f"mask must be (H, W) = {image.shape[:2]}, got {mask.shape}")

    coverage = float(mask.mean())
    lum = luminance(linear_to_srgb(image)).astype(np.float64)
    contrast = float(lum[mask].std()) if mask.any() else 0.0
    interior = scipy.ndimage.binary_erosion(mask, iterations=2)
    laplacian = scipy.ndimage.laplace(lum)
    sharpness = float(laplacian[interior].var()) if interior.sum() > 1 else 0.0
    parts = np.array(
        [
            min(coverage / full_coverage, 1.0),
            1.0 - np.exp(-contrast / contrast_reference),
            1.0 - np.exp(-sharpness / sharpness_reference),
        ]
    )
    score = float(np.prod(parts) ** (1.0 / 3.0))
    return ViewQuality(coverage, contrast, sharpness, parts, score)


def keep_views(qualities: list[ViewQuality], threshold: float) -> np.ndarray:
    """(n,) bool, True for views whose score reaches `threshold` in [0, 1]."""
    if not 0.0 <= threshold <= 1.0:
        raise ValueError(f"threshold must be in [0, 1], got {threshold}")
    return np.array([q.score >= threshold for q in qualities], dtype=bool)
