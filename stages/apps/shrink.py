"""Shrinkage of a completion toward the mean known colour, by how well the surface predicts the
colour of this mesh.

A completion's unseen texels are a regression of colour on geometry. Where the texture follows
the geometry (dirt in cavities, wear on ridges) the regression is worth its variance; where it
does not (noise, stripes, one dominant colour), every regression adds colour that is not there
and the mean known colour is the better estimate (James and Stein: shrink a noisy estimate
toward the grand mean by how much of its spread is signal). How much it is signal is measured
on the known texels themselves, without the truth of any unseen one:

1. `predictability`: each known texel predicted by the `surface_knn` regression from the known
   texels of *other* spatial blocks (`held_out_prior`, the spatial-block cross-validation that
   build_patches' training prior uses), and the least-squares weight w in [0, 1] of
   `colour - mean ~ w (prediction - mean)` over them: 1 where the surface predicts colour as
   well as the regression says, 0 where its predictions are no better than the mean.
2. `shrink_toward_mean`: every texel that was not known becomes `mean + w (texel - mean)`.
"""

from __future__ import annotations

import numpy as np

from stages.baselines.surface import SurfaceData
from stages.baselines.surface_knn import held_out_prior


def predictability(texture: np.ndarray, known: np.ndarray, surface: SurfaceData,
                   features: np.ndarray, *, rng: np.random.Generator) -> float:
    """The cross-validated shrinkage weight w in [0, 1] (step 1 of the module docstring).

    texture  : (T, T, 3) float, known : (T, T) bool, surface : its `SurfaceData`
    features : `texel_features(surface, surface_features(mesh, rng))`
    rng      : deals the spatial blocks into folds
    returns  : w; 0 when the held-out predictions do not vary (nothing to scale)
    """
    source = known & surface.mapped
    if not source.any():
        raise ValueError("predictability needs known texels on the mesh's UV-mapped region; "
                         "the partial texture knows none")
    held_out = held_out_prior(texture, known, surface, features, rng=rng, where=source)
    colour = texture[source].astype(np.float64)
    mean = colour.mean(axis=0)
    deviation = held_out[source] - mean
    spread = float((deviation * deviation).sum())
    if spread <= 0.0:
        return 0.0
    return float(np.clip(((colour - mean) * deviation).sum() / spread, 0.0, 1.0))


def shrink_toward_mean(texture: np.ndarray, known: np.ndarray, mapped: np.ndarray,
                       weight: float) -> np.ndarray:
    """Every texel not known moved toward the mean known colour (step 2 of the docstring).

    texture : (T, T, 3) float completion, known : (T, T) bool, mapped : (T, T) bool UV-mapped
    weight  : w in [0, 1] (1: unchanged, 0: the mean colour)
    returns : (T, T, 3) of the texture's dtype; known texels bit-identical; the mean is over the
              known mapped texels, as `mean_colour` takes it
    """
    if not 0.0 <= weight <= 1.0:
        raise ValueError(f"shrink weight must be in [0, 1], got {weight}")
    source = known & mapped
    if not source.any():
        raise ValueError("shrink_toward_mean needs known texels on the UV-mapped region")
    mean = texture[source].mean(axis=0, dtype=np.float64)
    shrunk = (mean + weight * (texture - mean)).astype(texture.dtype)
    return np.where(known[..., None], texture, shrunk)
