"""UV-space texture completion baselines: fill the unknown texels of a partial texture from the
known ones, treating the texture atlas as a plain image (no seams, no geometry).

Every baseline has one signature, `fill(texture, known, mapped) -> completed`:

texture : (T, T, 3) float32 or float64, linear colour in [0, 1]; values at unknown texels are
          ignored (they may be anything, NaN included)
known   : (T, T) bool, texels that received a back-projection (T'_alpha); at least one
mapped  : (T, T) bool, texels some face maps to; the ones the evaluation scores
completed : (T, T, 3), the texture's dtype; every known texel bit-identical to the input, every
          other texel filled from known texels only. Unmapped texels are filled too, as padding
          that bilinear lookups across UV-island borders can read.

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
- `nearest_fill`: each texel copies its nearest known texel (Euclidean distance in texels).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from types import MappingProxyType

import cv2
import numpy as np
from scipy import ndimage


def telea_fill(
    texture: np.ndarray, known: np.ndarray, mapped: np.ndarray, *, radius: float = 3.0
) -> np.ndarray:
    """Complete a texture with Telea inpainting (see the module docstring for the contract).

    radius : neighbourhood radius in texels that each filled texel averages over
    """
    texture, known = _check(texture, known, mapped)
    hole = (~known).astype(np.uint8)
    source = np.where(known[:, :, None], np.clip(texture, 0.0, 1.0), 0.0)
    source = np.round(source * 65535.0).astype(np.uint16)
    filled = np.stack(
        [cv2.inpaint(source[:, :, c].copy(), hole, radius, cv2.INPAINT_TELEA) for c in range(3)],
        axis=2,
    )
    return _keep_known(texture, known, filled / 65535.0)


def fsr_fill(
    texture: np.ndarray, known: np.ndarray, mapped: np.ndarray, *, max_size: int = 512
) -> np.ndarray:
    """Complete a texture with FSR_FAST inpainting (see the module docstring for the contract).

    max_size : largest side FSR runs at; bigger textures are box-downsampled (known texels only)
               to fit, completed, and the fill upsampled bilinearly
    """
    texture, known = _check(texture, known, mapped)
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
    return _keep_known(texture, known, filled)


def nearest_fill(texture: np.ndarray, known: np.ndarray, mapped: np.ndarray) -> np.ndarray:
    """Complete a texture by copying each texel's nearest known texel (see the module
    docstring for the contract)."""
    texture, known = _check(texture, known, mapped)
    _, (rows, cols) = ndimage.distance_transform_edt(~known, return_indices=True)
    return _keep_known(texture, known, texture[rows, cols])


UV_BASELINES: Mapping[str, Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]] = (
    MappingProxyType({"telea": telea_fill, "fsr": fsr_fill, "nearest": nearest_fill})
)


def _check(
    texture: np.ndarray, known: np.ndarray, mapped: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Check the shared contract; returns the float texture and the known mask."""
    texture = np.asarray(texture)
    if not np.issubdtype(texture.dtype, np.floating):
        raise ValueError(
            f"texture must be float linear colour in [0, 1], got {texture.dtype}: "
            "decode 8-bit textures to float first"
        )
    if texture.ndim != 3 or texture.shape[2] != 3:
        raise ValueError(f"texture must be (T, T, 3) RGB, got {texture.shape}")
    for name, m in (("known", known), ("mapped", mapped)):
        m = np.asarray(m)
        if m.shape != texture.shape[:2] or m.dtype != bool:
            raise ValueError(
                f"{name} must be (T, T) = {texture.shape[:2]} bool, got {m.shape} {m.dtype}"
            )
    known = np.asarray(known)
    if not known.any():
        raise ValueError(
            "known has no texel: a baseline fills from known texels, so it needs at least one "
            "(check the back-projection that produced the partial texture)"
        )
    return texture, known


def _keep_known(texture: np.ndarray, known: np.ndarray, filled: np.ndarray) -> np.ndarray:
    """The fill at unknown texels, the input (bit for bit) at known ones, in the input's dtype."""
    out = np.asarray(filled, dtype=texture.dtype).copy()
    out[known] = texture[known]
    assert np.isfinite(out[~known]).all(), "a baseline left a non-finite texel"
    return out
