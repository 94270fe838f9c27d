"""What follows a completion's averaged passes: the texture continued across the view's edge,
then the detail the averaging took out put back, band by band (`complete`'s last two steps).

1. `continuation="kriging"` adds, on the texels not known, what the `surface_knn` regression
   leaves unexplained on the known texels, kriged into the unseen texels beside them
   (`stages.baselines.surface_kriging.regression_kriging`), so the texture goes on across the
   view's edge instead of restarting from the regression there.
2. `detail` moves each band's energy in the new texels `strength` of the way toward the known
   texels' (`stages.apps.detail.transfer_detail`), from a donor texture: the regression kriging
   fill (`"surface_kriging"`, whose detail follows the geometry) or a copy of known patches
   (`"geometry_nn"`).
Both draw from generators made from `seed` alone (one per step), so a completion's own draws
do not move them.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from stages.apps.detail import transfer_detail
from stages.baselines.geometry_nn import geometry_nn_fill
from stages.baselines.surface import SurfaceData
from stages.baselines.surface_kriging import Covariance, regression_kriging
from stages.geometry.raycast import RayCaster


class Finished(NamedTuple):
    """texture: (T, T, 3) float32 in [0, 1]; gains: the detail's gain per band, or None
    without detail; covariance: the continuation's fitted covariance, or None without it."""

    texture: np.ndarray
    gains: list[float] | None
    covariance: Covariance | None


def finish_completion(completed: np.ndarray, partial: np.ndarray, known: np.ndarray,
                      surface: SurfaceData, caster: RayCaster, seed: int, *,
                      continuation: str = "kriging", detail: str = "surface_kriging",
                      scales: Sequence[float] = (1.0, 2.0, 4.0, 8.0),
                      strength: float = 0.5) -> Finished:
    """The continuation, then the detail, of `completed`.

    completed    : (T, T, 3) float32 the averaged (and shrunk) completion
    partial      : (T, T, 3) float32 the test view's partial texture, `known` where it holds
    known        : (T, T) bool texels the view gave
    surface      : `SurfaceData` of the mesh at T; its `mapped` texels are completed
    continuation : "kriging" or "none"
    detail       : "surface_kriging", "geometry_nn" or "none"
    scales       : Gaussian stds in texels, increasing, one detail band each
    strength     : share of each band's missing energy put back, in [0, 1]
    """
    if continuation not in ("kriging", "none"):
        raise ValueError(f"unknown continuation {continuation!r}: use 'kriging' or 'none'")
    if detail not in ("surface_kriging", "geometry_nn", "none"):
        raise ValueError(f"unknown detail {detail!r}: use 'surface_kriging', 'geometry_nn' "
                         "or 'none'")
    new = surface.mapped & ~known
    texture, covariance, gains = completed, None, None
    if continuation == "kriging" or detail == "surface_kriging":
        regression, correction, fitted = regression_kriging(
            partial, known, surface, rng=np.random.default_rng([seed, 6]))
    if continuation == "kriging":
        texture = np.where(new[..., None], np.clip(texture + correction, 0.0, 1.0),
                           texture).astype(np.float32)
        covariance = fitted
    if detail != "none":
        donor = regression if detail == "surface_kriging" else geometry_nn_fill(
            partial, known, surface, caster=caster, rng=np.random.default_rng([seed, 5]))
        texture, gains = transfer_detail(texture, donor, partial, known, surface.mapped,
                                         scales=scales, strength=strength)
    return Finished(texture, gains, covariance)
