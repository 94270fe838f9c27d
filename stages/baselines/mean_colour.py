"""Mean-colour completion: every unknown texel takes the mean colour of the known texels.

The floor every completion must clear: the mean is the constant of least squared error over the
known texels, so on a texture with one dominant colour it can beat every UV-space inpainting on
PSNR (smoke urchin, 256^2: 15.98 dB over unseen texels against FSR's 15.68), while it has no
texture at all (its patch-distribution distance there is the worst of all methods, by far).
The mean runs over the known texels that some face maps to (the partial texture's known region
on the surface; known padding in the UV gutters would count twice), over all known texels when
none is mapped. Keeps the baseline contract of `stages.baselines.surface`.
"""

from __future__ import annotations

import numpy as np

from stages.baselines.surface import SurfaceData, check_inputs, keep_known


def mean_colour_fill(texture: np.ndarray, known: np.ndarray, surface: SurfaceData) -> np.ndarray:
    """Complete a texture with the mean known colour (see the module docstring).

    texture : (T, T, 3) float, known : (T, T) bool, surface : `SurfaceData` (T, T)
    returns : (T, T, 3) texture's dtype; unknown texels (mapped or not) the mean, computed in
              float64 and rounded once to the dtype
    """
    texture, known = check_inputs(texture, known, surface)
    source = known & surface.mapped
    if not source.any():
        source = known
    mean = texture[source].mean(axis=0, dtype=np.float64)
    return keep_known(texture, known, np.broadcast_to(mean, texture.shape))
