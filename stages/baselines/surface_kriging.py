"""Regression kriging: the `surface_knn` regression of colour on surface features, plus what it
leaves unexplained on the known texels carried into the unseen texels beside them.

Beside the known region the unseen texture goes on as the known one does (the noise, spots and
stripes of a texture are spatially correlated), and neither a regression on geometry nor a
completion from patches continues it: on the benchmark's cylinder, the unseen texels within
0.02 units of the known region score 18.7 dB for the completion and 25.6 dB once the residual
is kriged into them. This is the geostatistics answer (regression kriging; Hengl et al. 2007),
with no learning:

1. `surface_knn_fit`: the regression's prediction at every mapped texel, the known ones
   included (`stages.baselines.surface_knn`).
2. The residual r = known colour - prediction, at the known texels.
3. `fit_covariance`: an exponential covariance of r over 3-D distance on the surface,
   C(d) = sill exp(-d / length), plus a white part (the nugget) of at least `NUGGET_FLOOR` of
   r's variance, fitted by least squares to the mean products of texel pairs binned by distance.
4. `krige`: simple kriging (mean 0) of r at every unseen mapped texel from its `k` nearest known
   texels. A few `length`s from the known region the kriged residual is 0.
5. The fill: prediction + kriged residual at the unseen texels, clipped to [0, 1]; known texels
   as given, unmapped texels padded (`surface_knn`'s padding).

`regression_kriging` returns the fill with step 4 as a texture (the correction) and the fitted
covariance: `complete`'s `continuation: kriging` adds the correction to the model's completion,
and its `detail: surface_kriging` takes bands from the fill. `surface_kriging_fill` keeps the
baseline contract of `stages.baselines.surface`.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.optimize import nnls
from scipy.spatial import cKDTree

from stages.baselines.surface import SurfaceData, check_inputs, keep_known
from stages.baselines.surface_knn import pad_filled, surface_knn_fit
from stages.geometry.raycast import cpu_threads
from stages.geometry.uvraster import interpolate

NUGGET_FLOOR = 0.05  # least white share of the residual's variance (keeps the solves stable)
_PAIRS = 300_000  # texel pairs of each kind (any two; a texel and a near neighbour) in the fit
_NEAR = 16  # near pairs: a texel and one of its 15 nearest known texels
_CHUNK = 4096  # unseen texels per batched solve
REACH = 7.0  # lengths beyond which a target is left at 0: exp(-7) < 0.001


class Covariance(NamedTuple):
    """C(d) = sill exp(-d / length) for d > 0, sill + nugget at d = 0 (unit-cube units)."""

    length: float
    sill: float
    nugget: float

    def __call__(self, distance: np.ndarray) -> np.ndarray:
        return self.sill * np.exp(-np.asarray(distance) / self.length)


def fit_covariance(points: np.ndarray, residual: np.ndarray, rng: np.random.Generator,
                   *, pairs: int = _PAIRS) -> Covariance:
    """Step 3 of the module docstring.

    points   : (n, 3) float positions of the known texels; residual : (n, C) float
    rng      : draws the pairs
    returns  : the fitted `Covariance`; sill 0 when r has no spatial correlation at all
    """
    points, residual = np.asarray(points, np.float64), np.asarray(residual, np.float64)
    n = len(points)
    if n < 2 or residual.shape[0] != n:
        raise ValueError(f"fit_covariance needs >= 2 points and one residual row per point, got "
                         f"{points.shape} and {residual.shape}")
    variance = float((residual ** 2).mean())
    if variance <= 0.0:
        return Covariance(1.0, 0.0, 0.0)
    near = rng.integers(n, size=pairs)
    _, neighbours = cKDTree(points).query(points[near], k=min(_NEAR, n), workers=cpu_threads())
    i = np.concatenate([rng.integers(n, size=pairs), near])
    j = np.concatenate([rng.integers(n, size=pairs),
                        neighbours[np.arange(pairs), rng.integers(1, neighbours.shape[1], pairs)]])
    distance = np.linalg.norm(points[i] - points[j], axis=1)
    product = (residual[i] * residual[j]).mean(axis=1)
    edges = np.concatenate([[0.0], np.geomspace(2e-3, 0.5, 30)])
    bins = np.digitize(distance, edges) - 1
    inside = (bins >= 0) & (bins < len(edges) - 1) & (i != j)
    count = np.bincount(bins[inside], minlength=len(edges) - 1)
    mean = np.bincount(bins[inside], weights=product[inside], minlength=len(edges) - 1)
    enough = count > 100
    if not enough.any():  # every known texel far from every other: nothing to fit a length on
        return Covariance(1.0, 0.0, variance)
    centres = 0.5 * (edges[1:] + edges[:-1])[enough]
    mean = mean[enough] / count[enough]
    best = (np.inf, 1.0, 0.0)
    for length in np.geomspace(0.003, 0.5, 40):
        (sill,), error = nnls(np.exp(-centres / length)[:, None], mean)
        if error < best[0]:
            best = (error, float(length), float(sill))
    _, length, sill = best
    sill = min(sill, (1.0 - NUGGET_FLOOR) * variance)
    return Covariance(length, sill, variance - sill)


def krige(known_points: np.ndarray, known_values: np.ndarray, targets: np.ndarray,
          covariance: Covariance, *, k: int = 32) -> np.ndarray:
    """Step 4: simple kriging (mean 0) of the values at the target points. A target farther than
    `REACH` lengths from every known point is left at 0 (there the covariance is below a
    thousandth of the sill, and the k-d tree's search for k far neighbours is what costs).

    known_points : (n, 3), known_values : (n, C), targets : (m, 3) float
    k            : known points per target (fewer when fewer are known)
    returns      : (m, C) float64
    """
    if k < 1:
        raise ValueError(f"krige needs k >= 1 known points per target, got {k}")
    out = np.zeros((len(targets), known_values.shape[1]))
    if covariance.sill <= 0.0 or len(targets) == 0:
        return out
    k = min(k, len(known_points))
    tree = cKDTree(known_points)
    gap, _ = tree.query(targets, k=1, distance_upper_bound=REACH * covariance.length,
                        workers=cpu_threads())
    near = np.flatnonzero(np.isfinite(gap))
    eye = covariance.nugget * np.eye(k)
    for start in range(0, len(near), _CHUNK):
        rows = near[start:start + _CHUNK]
        distance, nearest = tree.query(targets[rows], k=k, workers=cpu_threads())
        distance, nearest = distance.reshape(len(rows), k), nearest.reshape(len(rows), k)
        around = known_points[nearest] - targets[rows][:, None]  # (r, k, 3), centred
        gram = around @ around.transpose(0, 2, 1)
        norms = np.einsum("rii->ri", gram)
        between = np.sqrt(np.maximum(norms[:, :, None] + norms[:, None] - 2.0 * gram, 0.0))
        weights = np.linalg.solve(covariance(between) + eye, covariance(distance)[..., None])
        out[rows] = np.einsum("rk,rkc->rc", weights[..., 0], known_values[nearest])
    return out


def regression_kriging(texture: np.ndarray, known: np.ndarray, surface: SurfaceData, *,
                       rng: np.random.Generator, k: int = 32
                       ) -> tuple[np.ndarray, np.ndarray, Covariance | None]:
    """Steps 1-5 of the module docstring, from one regression fit.

    texture, known, surface : as the baseline contract
    rng     : draws the occlusion rays of the features (as `surface_knn_fill`), then the pairs
    k       : known texels per kriged texel
    returns : (the (T, T, 3) fill of the texture's dtype; the (T, T, 3) float32 correction of
              step 4, the kriged residual at every unseen mapped texel and 0 elsewhere; the
              fitted covariance, or None when nothing is unseen or fewer than 2 texels are
              known, the correction then 0)
    """
    texture, known = check_inputs(texture, known, surface)
    fit = surface_knn_fit(texture, known, surface, rng=rng)
    mapped = surface.mapped
    source, target = known & mapped, mapped & ~known
    correction = np.zeros(texture.shape, dtype=np.float32)
    covariance = None
    if source.sum() >= 2 and target.any():
        points = interpolate(surface.raster, surface.mesh.vertices)
        residual = texture[source].astype(np.float64) - fit[source]
        covariance = fit_covariance(points[source], residual, rng)
        correction[target] = krige(points[source], residual, points[target], covariance, k=k)
    out = np.where(known[..., None], texture, np.clip(fit + correction, 0.0, 1.0))
    fill = keep_known(texture, known, pad_filled(out, known | mapped))
    return fill, correction, covariance


def surface_kriging_fill(texture: np.ndarray, known: np.ndarray, surface: SurfaceData, *,
                         rng: np.random.Generator, k: int = 32) -> np.ndarray:
    """Complete a texture by regression kriging (step 5 of the module docstring).

    texture : (T, T, 3) float, known : (T, T) bool, surface : `SurfaceData` (T, T)
    rng     : as `regression_kriging`; k : known texels per kriged texel
    returns : (T, T, 3) texture's dtype
    """
    return regression_kriging(texture, known, surface, rng=rng, k=k)[0]
