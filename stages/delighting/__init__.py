"""De-lighting: turn a lit view into albedo (and optionally materials), per view.

Backends share one call shape, `(image, normals, mask) -> DelitView`:
- `sh.delight_sh` (default): fits 2nd-order spherical-harmonic shading to the known normals and
  divides it out; no weights needed.
- `onnx_backend.OnnxDelighter`: a user's intrinsic-decomposition network through onnxruntime.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class DelitView:
    """One de-lit view. Images are row-major, row 0 at the top; zero outside the mask.

    albedo          : (H, W, 3) float32 linear RGB in [0, 1]
    confidence      : (H, W) float32 in [0, 1], how far the albedo can be trusted per pixel
    valid           : False when the view could not be de-lit (too few pixels, degenerate
                      normals); albedo is then zero and confidence zero
    shading         : (H, W, 3) float32 linear shading the image was divided by, or None
    sh_coefficients : (9, 3) float32 irradiance SH coefficients per RGB channel (equal columns for
                      the grey `sh` fit), or None
    roughness       : (H, W) float32 in [0, 1], or None
    metallic        : (H, W) float32 in [0, 1], or None
    """

    albedo: np.ndarray
    confidence: np.ndarray
    valid: bool
    shading: np.ndarray | None = None
    sh_coefficients: np.ndarray | None = None
    roughness: np.ndarray | None = None
    metallic: np.ndarray | None = None
