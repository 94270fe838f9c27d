"""UV-space texture completion baselines: fill the unknown texels of a partial texture from the
known ones, treating the texture atlas as a plain image (no seams, no geometry).

Each keeps the baseline contract of `stages.baselines.surface` (`fill(texture, known, surface,
**options) -> completed`); of the surface they use only the mapped texels.

The methods:
- `telea_fill`: Telea's fast-marching inpainting, "An image inpainting technique based on the
  fast marching method" (J. Graphics Tools 2004), via `cv2.inpaint`, per channel in 16 bits:
  OpenCV's float path extrapolates gradients without bound (fills far from the known region
  reach -1 or 2), while its integer paths saturate at every step.
- `fsr_fill`: frequency-selective reconstruction (Seiler, Jonscher, Schoeberl and Kaup 2015),
  `cv2.xphoto.inpaint` with INPAINT_FSR_FAST, on RGB. It costs about 9 s at 512^2 and 38 s at
  1024^2 here (more the more is unknown), so larger textures are completed at `max_size` and the
  fill is upsampled. OpenCV returns FSR results as 8-bit, so fills carry 8-bit precision. (OpenCV
  suggests Lab input; on a half-unknown 512^2 texture its Lab fill faded to black far from the
  known texels, 12 dB against 20 dB for RGB, so RGB it is.)
- `nearest_fill`: each texel copies its nearest known texel (Euclidean distance in texels);
  `nearest_known` is the same copy over plain arrays, for callers without a mesh.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage

from stages.baselines.surface import SurfaceData, check_inputs, keep_known


def telea_fill(
    texture: np.ndarray, known: np.ndarray, surface: SurfaceData, *, radius: float = 3.0
) -> np.ndarray:
    """Complete a texture with Telea inpainting (see the module docstring for the contract).

    radius : neighbourhood radius in texels that each filled texel averages over
    """
    texture, known = check_inputs(texture, known, surface)
    hole = (~known).astype(np.uint8)
    source = np.where(known[:, :, None], np.clip(texture, 0.0, 1.0), 0.0)
    source = np.round(source * 65535.0).astype(np.uint16)
    filled = np.stack(
        [cv2.inpaint(source[:, :, c].copy(), hole, radius, cv2.INPAINT_TELEA) for c in range(3)],
        axis=2,
    )
    return keep_known(texture, known, filled / 65535.0)


def fsr_fill(
    texture: np.ndarray, known: np.ndarray, surface: SurfaceData, *, max_size: int = 512
) -> np.ndarray:
    """Complete a texture with FSR_FAST inpainting (see the module docstring for the contract).

    max_size : largest side FSR runs at; bigger textures are box-downsampled (known texels only)
               to fit, completed, and the fill upsampled bilinearly
    """
    texture, known = check_inputs(texture, known, surface)
    h, w = known.shape
    scale = min(1.0, max_size / max(h, w))
    small = (max(1, round(w * scale)), max(1, round(h * scale)))  # OpenCV (width, height)

    # 1. Known colours and coverage at the working size (a normalised box filter over known
    #    texels, so unknown values never mix in); a working texel is known when half covered.
    source = np.where(known[:, :, None], texture, 0.0).astype(np.float32)
    coverage = known.astype(np.float32)
    if scale < 1.0:
        source = cv2.resize(source, small, interpolation=cv2.INTER_AREA)
        coverage = cv2.resize(coverage, small, interpolation=cv2.INTER_AREA)
        source = source / np.maximum(coverage, 1e-6)[:, :, None]
    known_small = coverage >= 0.5
    if not known_small.any():
        known_small = coverage == coverage.max()

    # 2. FSR on the RGB texels (OpenCV returns the result as 8-bit).
    result = np.zeros(source.shape, np.uint8)
    cv2.xphoto.inpaint(
        np.clip(source, 0.0, 1.0).astype(np.float32),
        known_small.astype(np.uint8),
        result,
        cv2.xphoto.INPAINT_FSR_FAST,
    )
    filled = result.astype(np.float32) / 255.0

    # 3. Back to full size; known texels are restored from the input below.
    if scale < 1.0:
        filled = cv2.resize(filled, (w, h), interpolation=cv2.INTER_LINEAR)
    return keep_known(texture, known, filled)


def nearest_fill(texture: np.ndarray, known: np.ndarray, surface: SurfaceData) -> np.ndarray:
    """Complete a texture by copying each texel's nearest known texel (see the module
    docstring for the contract)."""
    texture, known = check_inputs(texture, known, surface)
    return keep_known(texture, known, nearest_known(texture, known))


def nearest_known(texture: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Every texel the value of its nearest known texel (Euclidean distance in texels; ties go
    to scipy's `distance_transform_edt` choice).

    texture : (T, T, ...) any dtype; known : (T, T) bool, at least one texel
    returns : texture's shape and dtype (known texels are their own nearest)
    """
    texture, known = np.asarray(texture), np.asarray(known, dtype=bool)
    if known.shape != texture.shape[:2] or not known.any():
        raise ValueError(
            f"known must be a (T, T) = {texture.shape[:2]} mask with some texel set, got "
            f"{known.shape} with {np.count_nonzero(known)} set"
        )
    _, (rows, cols) = ndimage.distance_transform_edt(~known, return_indices=True)
    return texture[rows, cols]
