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

`held_out_weight` measures w on the completion itself instead of on the regression: one fold of
the known texels' spatial blocks is hidden, completed from the rest by the caller's completion,
and w is the least-squares weight of the hidden texels' colour on that prediction. Where the
network does better than the regression (it reads the kept neighbours and the references) the
weight is higher, so it shrinks less where shrinking costs.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from stages.baselines.surface import SurfaceData
from stages.baselines.surface_knn import held_out_prior, spatial_folds

_FLAT = 1e-10  # mean squared deviation below which a prediction is constant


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
    return fitted_weight(texture[source], held_out[source],
                         texture[source].mean(axis=0, dtype=np.float64))


def held_out_weight(texture: np.ndarray, known: np.ndarray, surface: SurfaceData,
                    complete: Callable[[np.ndarray, np.ndarray], np.ndarray], *,
                    rng: np.random.Generator, block: float = 0.25,
                    folds: int = 3) -> tuple[float, np.ndarray]:
    """The shrinkage weight of a completion, measured on the completion itself.

    texture, known, surface : as `predictability`
    complete : (texture, known) -> (T, T, 3) completed texture; called once, with the texels
               of one fold zeroed and not known
    rng      : deals the spatial cubes of side `block` (unit-cube units) into `folds` folds;
               the first fold is hidden
    returns  : (w in [0, 1], the (T, T) bool hidden texels); w is 0 when the prediction of the
               hidden texels does not vary, and 1 with nothing hidden when the known texels
               lie in the cubes of one fold (nothing to hold out: no shrinkage)
    """
    source = known & surface.mapped
    hidden = np.zeros_like(source)
    hidden[source] = spatial_folds(source, surface, rng, block=block, folds=folds) == 0
    if not hidden.any() or not (source & ~hidden).any():  # one fold holds every known texel
        return 1.0, np.zeros_like(source)
    kept = known & ~hidden
    predicted = np.asarray(complete(np.where(kept[..., None], texture, 0.0), kept))
    if predicted.shape != texture.shape:
        raise ValueError(f"the completion returned {predicted.shape}, expected {texture.shape}")
    mean = texture[source & ~hidden].mean(axis=0, dtype=np.float64)
    return fitted_weight(texture[hidden], predicted[hidden], mean), hidden


def fitted_weight(colour: np.ndarray, prediction: np.ndarray, mean: np.ndarray) -> float:
    """The least-squares w in [0, 1] of `colour - mean ~ w (prediction - mean)` over (n, 3)
    rows; 0 when the prediction does not vary (an RMS deviation under 1e-5: float32 rounding)."""
    deviation = np.asarray(prediction, dtype=np.float64) - mean
    spread = float((deviation * deviation).sum())
    if spread <= _FLAT * deviation.size:
        return 0.0
    residual = np.asarray(colour, dtype=np.float64) - mean
    return float(np.clip((residual * deviation).sum() / spread, 0.0, 1.0))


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
