"""The training patches of one view's partial texture: what `build_patches` writes per view, and
what `complete`'s test-time adaptation trains on (no file I/O).

Local cameras are sampled as in the paper (a face by the view's face weights, a point in it, up
towards a random corner, a distance along the normal and a field of view from ranges) and
rendered into patches of albedo, known-alpha, camera-frame normals and positions relative to the
centre pixel, and the surface features of each pixel's point. Cameras whose patch is mostly
unknown are drawn again. Each patch also carries the surface prior its holes show in training:
the partial texture filled by surface-feature nearest neighbours, every known texel predicted
from the known texels of other spatial blocks (`held_out_prior`), rendered by the same camera.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from stages.baselines.surface import SurfaceData
from stages.baselines.surface_knn import held_out_prior
from stages.geometry.mesh import Mesh
from stages.geometry.patches import render_patches
from stages.geometry.raycast import GBuffer, RayCaster
from stages.geometry.sampling import sample_local_cameras
from stages.geometry.texture import render_materials, texels_read

FIELDS = ("albedo", "known", "coverage", "normals", "positions", "features")


@dataclass(frozen=True)
class PatchSampling:
    """How the patches of a view are drawn (the `build_patches` parameters of that name)."""

    count: int = 64  # patches kept
    patch_size: int = 32  # side in pixels
    distance: tuple[float, float] = (0.15, 0.35)  # camera distance along the normal (low, high)
    fov: tuple[float, float] = (0.4, 0.8)  # field of view, radians (low, high)
    min_known: float = 0.3  # least known fraction of a patch's covered pixels
    prior_block: float = 0.25  # side of the held-out prior's spatial blocks

    def __post_init__(self) -> None:
        if self.count < 1 or self.patch_size < 1:
            raise ValueError(f"count and patch_size must be >= 1, got {self.count}, "
                             f"{self.patch_size}")
        for name in ("distance", "fov"):
            low, high = getattr(self, name)
            if not 0 < low <= high:
                raise ValueError(f"{name} must satisfy 0 < low <= high, got {(low, high)}")


class ViewSample(NamedTuple):
    """The patches of one view, stacked: `arrays` maps FIELDS and "prior" to (N, H, W[, C])
    float32 arrays (albedo and prior 0 where not known / not covered); `metas` the N local
    cameras (camera, face, point, distance, fov); `gbuffers` their renders."""

    arrays: dict[str, np.ndarray]
    metas: list[dict]
    gbuffers: list[GBuffer]


def sample_view_patches(
    mesh: Mesh,
    caster: RayCaster,
    texture: np.ndarray,
    alpha: np.ndarray,
    face_weights: np.ndarray,
    surface: SurfaceData,
    texel_features: np.ndarray,
    conditioning: np.ndarray,
    rng: np.random.Generator,
    sampling: PatchSampling = PatchSampling(),
) -> ViewSample | None:
    """Up to `sampling.count` patches of the view, or None when no camera reached `min_known`.

    texture, alpha : (T, T, 3) partial albedo (gutters padded) and (T, T) {0, 1} alpha
    face_weights   : (F,) the view's face sampling weights
    surface        : `surface_data(mesh, T)`
    texel_features : `texel_features(surface, surface_features(mesh, rng))`, the held-out
                     prior's features
    conditioning   : (V, 5) `conditioning_features(mesh)`, rendered into the patches
    """
    s = sampling
    kept, metas, gbuffers = [], [], []
    for _attempt in range(8):
        need = s.count - len(metas)
        if need <= 0 or face_weights.sum() <= 0:
            break
        cams = sample_local_cameras(mesh, face_weights, 2 * need, rng, s.distance, s.fov,
                                    s.patch_size)
        patches = render_patches(mesh, caster, cams.cameras, texture, alpha,
                                 features=conditioning)
        covered = patches.coverage.sum(axis=(1, 2))
        good = patches.known.sum(axis=(1, 2)) >= s.min_known * np.maximum(covered, 1)
        for i in np.flatnonzero(good & (covered > 0))[:need]:
            kept.append({f: getattr(patches, f)[i] for f in FIELDS})
            gbuffers.append(patches.gbuffers[i])
            metas.append({"camera": cams.cameras[i].to_dict(), "face": int(cams.faces[i]),
                          "point": cams.points[i].tolist(), "distance": float(cams.distances[i]),
                          "fov": float(cams.fov_y[i])})
    if not metas:
        return None
    arrays = {f: np.stack([k[f] for k in kept]).astype(np.float32) for f in FIELDS}
    arrays["albedo"] *= arrays["known"][..., None]
    prior = held_out_prior(texture, alpha > 0, surface, texel_features, rng=rng,
                           block=s.prior_block, where=texels_read(gbuffers, len(texture)))
    arrays["prior"] = (np.stack([m.albedo for m in render_materials(gbuffers, prior)])
                       * arrays["coverage"][..., None]).astype(np.float32)
    return ViewSample(arrays, metas, gbuffers)
