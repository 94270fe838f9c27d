"""Surface-feature nearest neighbours: every unseen texel takes the mean colour of the known
texels whose intrinsic surface features are nearest.

The features are what a texture artist bakes to drive wear and dirt (curvature and ambient
occlusion maps): per vertex, convexity at a fine and a coarse scale and ambient occlusion
(`stages.views.features.surface_features`, interpolated to the texel centres). Unlike a local
patch's camera-frame normals they see beyond the patch (the coarse scale, the occlusion by the
rest of the mesh), and unlike world orientation and height they do not change when the mesh
is turned. Steps:
1. Features of every mapped texel, each standardised by its mean and spread over the known
   texels.
2. For every mapped unknown texel, the `k` known texels nearest in that 3-D space (a k-d tree,
   exact), and the mean of their colours.
3. Unmapped texels copy the nearest known or filled texel (`nearest_known`), as padding.

It is a regression of colour on geometry, fitted on the known texels: where the texture follows
curvature and occlusion it recovers it without any patch matching, and where it does not (a
texture of noise or stripes) it is a blurred mean. `complete` shows it in the holes of the
model's targets (`prior: surface`). Keeps the baseline contract of `stages.baselines.surface`;
`rng` draws the occlusion rays, so a fixed generator gives a fixed result.

`held_out_prior` is the same regression as a training patch's prior (`build_patches`): it
predicts the known texels too, each from the known texels outside its own spatial block
(spatial-block cross-validation), so that a training hole's prior never saw its colour and comes
from elsewhere on the surface, as a completion's unseen texels' prior does.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from stages.baselines.surface import SurfaceData, check_inputs, keep_known
from stages.baselines.uv_inpaint import nearest_known
from stages.geometry.raycast import cpu_threads
from stages.geometry.uvraster import interpolate
from stages.views.features import SurfaceFeatures, surface_features

# Columns of `SurfaceFeatures.as_matrix()` used: convexity fine and coarse, occlusion. Adding
# up-facing and height (world orientation) was worse on 3 of the benchmark's 3 meshes tried.
_COLUMNS = [0, 1, 2]
_CHUNK = 32768  # queries per k-d tree call


def texel_features(surface: SurfaceData, features: SurfaceFeatures) -> np.ndarray:
    """(T, T, 3) float32 features of every mapped texel (convexity fine, coarse, occlusion;
    0 at unmapped texels) from the mesh's `surface_features`."""
    return interpolate(surface.raster, features.as_matrix()[:, _COLUMNS])


def surface_knn_fill(
    texture: np.ndarray,
    known: np.ndarray,
    surface: SurfaceData,
    *,
    rng: np.random.Generator,
    k: int = 128,
) -> np.ndarray:
    """Complete a texture from the known texels of nearest surface features (see the module
    docstring).

    texture : (T, T, 3) float, known : (T, T) bool, surface : `SurfaceData` (T, T)
    rng     : draws the occlusion rays of `surface_features`
    k       : known texels averaged per unknown texel (fewer when fewer are known); measured on
              the benchmark's urchin, torus and cylinder, 128 beat 16 on every one
    returns : (T, T, 3) texture's dtype
    """
    texture, known = check_inputs(texture, known, surface)
    _check_k(k)
    mapped = surface.mapped
    source, target = known & mapped, mapped & ~known
    out = np.where(known[..., None], texture, 0.0)
    filled = known.copy()
    if source.any() and target.any():
        features = texel_features(surface, surface_features(surface.mesh, rng))
        out[target] = _knn_mean(features, texture, source, features[target], k)
        filled |= target
    return keep_known(texture, known, pad_filled(out, filled))


def surface_knn_fit(texture: np.ndarray, known: np.ndarray, surface: SurfaceData, *,
                    rng: np.random.Generator, k: int = 128) -> np.ndarray:
    """The regression's prediction at every mapped texel, the known ones included (each known
    texel among its own k neighbours: an in-sample fit, whose residual on the known texels is
    what `stages.baselines.surface_kriging` carries into the unseen ones).

    texture, known, surface, rng, k : as `surface_knn_fill`
    returns : (T, T, 3) float64, 0 at unmapped texels
    """
    texture, known = check_inputs(texture, known, surface)
    _check_k(k)
    mapped = surface.mapped
    source = known & mapped
    if not source.any():
        raise ValueError("no known texel is mapped: the surface regression fits on known texels "
                         "some face maps to")
    features = texel_features(surface, surface_features(surface.mesh, rng))
    out = np.zeros(texture.shape, dtype=np.float64)
    out[mapped] = _knn_mean(features, texture, source, features[mapped], k)
    return out


def held_out_prior(
    texture: np.ndarray,
    known: np.ndarray,
    surface: SurfaceData,
    features: np.ndarray,
    *,
    rng: np.random.Generator,
    k: int = 128,
    block: float = 0.25,
    folds: int = 6,
    where: np.ndarray | None = None,
) -> np.ndarray:
    """The surface_knn prediction at every texel, each known texel predicted without the known
    texels of its fold: the mesh's space is cut into cubes of side `block` (unit-cube units),
    the cubes dealt at random into `folds` folds.

    texture, known, surface : as `surface_knn_fill`
    features : `texel_features(surface, surface_features(mesh, rng))`, made once per mesh
    rng      : deals the cubes into folds
    where    : (T, T) bool, the texels wanted (e.g. `texels_read` by some renders), or None for
               all; the others are 0, which changes nothing at the wanted ones
    returns  : (T, T, 3) float32; unmapped texels copy the nearest mapped one; a fold that
               holds every known texel gets the mean known colour; zeros when none is known
    """
    texture, known = check_inputs(texture, known, surface)
    _check_k(k)
    if where is not None and (np.shape(where) != known.shape or np.asarray(where).dtype != bool):
        raise ValueError(f"where must be a (T, T) = {known.shape} bool mask of the texels "
                         f"wanted, got {np.asarray(where).dtype} {np.shape(where)}")
    mapped = surface.mapped
    source = known & mapped
    out = np.zeros(texture.shape, dtype=np.float32)
    if not source.any():
        return out
    # The wanted texels, an unmapped one standing for the mapped texel its padding copies.
    _, nearest = ndimage.distance_transform_edt(~mapped, return_indices=True)
    wanted = np.zeros_like(mapped)
    if where is None:
        wanted |= mapped
    else:
        wanted[nearest[0][where], nearest[1][where]] = True
    fold = spatial_folds(source, surface, rng, block=block, folds=folds)
    rows, cols = np.nonzero(source)
    predict = wanted[rows, cols]
    for f in np.unique(fold):
        inside = fold == f
        rest = source.copy()
        rest[rows[inside], cols[inside]] = False
        inside &= predict
        if not inside.any():
            continue
        at = rows[inside], cols[inside]
        out[at] = (texture[source].mean(axis=0) if not rest.any()  # nothing to hold out
                   else _knn_mean(features, texture, rest, features[at], k))
    target = wanted & ~source
    if target.any():
        out[target] = _knn_mean(features, texture, source, features[target], k)
    return np.where(mapped[..., None], out, out[nearest[0], nearest[1]])


def spatial_folds(source: np.ndarray, surface: SurfaceData, rng: np.random.Generator, *,
                  block: float, folds: int) -> np.ndarray:
    """(n,) int fold in [0, folds) of each texel of the (T, T) bool `source`, in row-major order:
    the mesh's space cut into cubes of side `block` (unit-cube units), the cubes dealt into the
    folds at random (a spatial-block cross-validation: a fold's texels are not beside the
    others')."""
    if block <= 0 or folds < 2:
        raise ValueError(f"spatial folds need block > 0 and folds >= 2, got block={block}, "
                         f"folds={folds}")
    cells = np.floor(interpolate(surface.raster, surface.mesh.vertices)[source] / block)
    _, cell = np.unique(cells.astype(np.int64), axis=0, return_inverse=True)
    return (rng.permutation(cell.max() + 1) % folds)[cell.reshape(-1)]


def _check_k(k: int) -> None:
    if k < 1:
        raise ValueError(f"surface_knn needs k >= 1 known texels per unknown texel, got {k}")


def _knn_mean(features: np.ndarray, texture: np.ndarray, source: np.ndarray,
              queries: np.ndarray, k: int) -> np.ndarray:
    """(n, 3) mean colour of the `k` texels of `source` nearest each of the (n, 3) feature
    `queries`, in the features standardised over `source` (a k-d tree, exact)."""
    x = features[source]
    mean, spread = x.mean(axis=0), np.maximum(x.std(axis=0), 1e-6)
    n = min(k, len(x))
    tree, colours = cKDTree((x - mean) / spread), texture[source].astype(np.float64)
    out = np.empty((len(queries), 3))
    for start in range(0, len(queries), _CHUNK):  # bounds the (chunk, k, 3) gather
        part = (queries[start:start + _CHUNK] - mean) / spread
        _, nearest = tree.query(part, k=n, workers=cpu_threads())
        out[start:start + _CHUNK] = colours[nearest.reshape(len(part), n)].mean(axis=1)
    return out


def pad_filled(out: np.ndarray, filled: np.ndarray) -> np.ndarray:
    """Texels outside `filled` copy the nearest filled one (`nearest_known`)."""
    return out if filled.all() else np.where(filled[..., None], out, nearest_known(out, filled))
