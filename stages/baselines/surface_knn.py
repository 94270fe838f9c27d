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
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from stages.baselines.surface import SurfaceData, check_inputs, keep_known
from stages.baselines.uv_inpaint import nearest_known
from stages.geometry.uvraster import interpolate
from stages.views.features import surface_features

# Columns of `SurfaceFeatures.as_matrix()` used: convexity fine and coarse, occlusion. Adding
# up-facing and height (world orientation) was worse on 3 of the benchmark's 3 meshes tried.
_COLUMNS = [0, 1, 2]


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
    if k < 1:
        raise ValueError(f"surface_knn needs k >= 1 known texels per unknown texel, got {k}")
    mapped = surface.mapped
    source, target = known & mapped, mapped & ~known
    out = np.where(known[..., None], texture, 0.0)
    filled = known.copy()
    if source.any() and target.any():
        per_vertex = surface_features(surface.mesh, rng).as_matrix()[:, _COLUMNS]
        features = interpolate(surface.raster, per_vertex)
        x = features[source]
        mean, spread = x.mean(axis=0), np.maximum(x.std(axis=0), 1e-6)
        tree = cKDTree((x - mean) / spread)
        n = min(k, len(x))
        _, nearest = tree.query((features[target] - mean) / spread, k=n)
        colours = texture[source].astype(np.float64)
        out[target] = colours[nearest.reshape(-1, n)].mean(axis=1)
        filled |= target
    if not filled.all():
        out = np.where(filled[..., None], out, nearest_known(out, filled))
    return keep_known(texture, known, out)
