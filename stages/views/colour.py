"""Luminance of linear RGB (the sRGB transfer functions live in stages.io.images)."""

from __future__ import annotations

import numpy as np

REC709 = np.array([0.2126, 0.7152, 0.0722])  # relative luminance weights of linear R, G, B


def luminance(rgb: np.ndarray) -> np.ndarray:
    """Rec. 709 relative luminance.

    rgb : (..., 3) float, linear RGB
    returns (...) float64
    """
    rgb = np.asarray(rgb, dtype=np.float64)
    if rgb.shape[-1:] != (3,):
        raise ValueError(f"rgb must be (..., 3), got {rgb.shape}")
    return rgb @ REC709
