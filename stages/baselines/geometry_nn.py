"""Geometry nearest-neighbour completion: the method's idea without a model.

GLOSS rests on geometric self-similarity: where the surface looks alike, the texture is alike.
This baseline uses that directly. Every unseen part of the surface copies the known texture patch
whose local geometry is nearest, and the copies are blended in UV space; a method that learns
from geometry should beat it.

From: the partial texture (known texels), the mesh and its UV raster (`SurfaceData`), a seeded
generator. Steps:
1. Faces: the fraction of each face's texels that are known. Source faces are the fully known
   ones (the best-known ones when none is); target weights are face area x unknown fraction.
2. Sources: `sources` local cameras (the paper's c-hat: distance `distance` along the normal, a
   field of view in `fov_range`) on source faces by area, rendered with the partial texture
   (`render_patches`: albedo, known pixels, camera-frame normals). A local camera's "up" is a
   random face corner, so each source also enters rotated by 90, 180 and 270 degrees in the
   image plane (images and camera-frame normals turned together).
3. Targets: local cameras on target faces by weight, `density` per unseen surface point on
   average, rendered for their geometry; each one's texel projection (`project_texels`).
4. Match: descriptors are multi-scale normal statistics at a grid of locations
   (`stages.apps.references.normal_statistics`), each dimension scaled by its spread over the
   sources; a target's distance to a rotated source is the mean squared difference over the
   locations covered in both (the pair needs half the target's covered locations), and it takes
   the nearest (source, rotation).
5. Copy and blend: the matched source's albedo, at its known pixels and weighted by a window
   that falls off from the patch centre (where the two patches' geometry agrees best), is the
   target's prediction; `fuse_patches` blends the predictions of overlapping targets per texel
   by back-projection weight, and the blend is written into unknown texels only.
6. Holes: unknown texels that no prediction reached (and unmapped padding) copy the nearest
   known or written texel (`nearest_known`). Known texels never change.

`geometry_prior` is the same copy in patch space, averaged over the k nearest sources: the
geometry prior a model sees in the holes of its patches (`ModelConfig.geometry_prior`).

Keeps the baseline contract of `stages.baselines.surface`. Deterministic for a given `rng` state:
all randomness is the camera placement of steps 2-3; the search is exhaustive. Cost is
`sources` + targets patch renders at `resolution` px, a (targets x 4 sources) descriptor
distance matrix and one texel projection per target.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from stages.apps.coverage import TexelProjection, project_texels, texel_map
from stages.apps.references import Features, normal_statistics
from stages.apps.sync import TexelValues, fuse_patches
from stages.baselines.surface import SurfaceData, check_inputs, keep_known
from stages.baselines.uv_inpaint import nearest_known
from stages.geometry.patches import Patches, render_patches
from stages.geometry.raycast import RayCaster
from stages.geometry.sampling import sample_local_cameras

# A texel takes the blend only when the summed known-pixel weight reaching it is at least this
# (below it, the copy rests on the rim of one patch; the hole fill does as well there).
_MIN_WEIGHT = 1e-3
# A source is kept when at least this fraction of its covered pixels is known.
_MIN_SOURCE_KNOWN = 0.5
# A (target, source) pair is compared only over at least this fraction of the target's valid
# descriptor locations.
_MIN_SHARED = 0.5


def geometry_nn_fill(
    texture: np.ndarray,
    known: np.ndarray,
    surface: SurfaceData,
    *,
    rng: np.random.Generator,
    sources: int = 512,
    density: float = 6.0,
    resolution: int = 32,
    distance: float = 0.25,
    fov_range: tuple[float, float] = (0.6, 0.6),
    grid: int = 8,
    window: float = 0.7,
    caster: RayCaster | None = None,
) -> np.ndarray:
    """Complete a texture by copying geometry-matched known patches (see the module docstring).

    texture    : (T, T, 3) float, known : (T, T) bool, surface : `SurfaceData` at (T, T)
    rng        : randomness of the source and target camera placement
    sources    : source patch cameras over the known faces (each enters in 4 rotations)
    density    : target cameras per unseen surface point, on average
    resolution : patch side in pixels, for sources and targets alike
    distance   : camera distance from the surface, unit-cube units (paper: 0.25)
    fov_range  : (low, high) vertical field of view in radians; one value (the default) gives
                 sources and targets the same scale, so a matched patch copies at its size
    grid       : descriptor locations per patch side (`normal_statistics`)
    window     : standard deviation of the Gaussian blending window, in half patch sides
    caster     : `RayCaster(surface.mesh)` when one is at hand, else built here
    returns    : (T, T, 3) texture's dtype
    """
    texture, known = check_inputs(texture, known, surface)
    if sources < 1 or not density > 0 or resolution < 8 or grid < 1 or not window > 0:
        raise ValueError(
            "need sources >= 1, density > 0, resolution >= 8, grid >= 1 and window > 0, got "
            f"{sources}, {density}, {resolution}, {grid}, {window}"
        )
    mesh, raster = surface
    mapped = surface.mapped
    out = np.where(known[..., None], texture, 0.0)  # unknown values never leak in
    filled = known.copy()
    unseen = mapped & ~known
    # 1. Faces: known fraction, source faces, target weights (none: only holes to fill).
    fraction = _face_known_fraction(raster.face_id, mapped, known, len(mesh.faces))
    source_weights, target_weights = _face_weights(mesh.face_areas, fraction)
    if unseen.any() and target_weights.sum() > 0:
        caster = RayCaster(mesh) if caster is None else caster
        clean, alpha = out.astype(np.float32), known.astype(np.float32)
        cams = {"distance_range": (distance, distance), "fov_range": fov_range,
                "resolution": resolution}
        # 2. Sources in 4 rotations.
        cameras = sample_local_cameras(mesh, source_weights, sources, rng, **cams).cameras
        source = _rotations(_usable(render_patches(mesh, caster, cameras, clean, alpha)))
        # 3. Targets and their texel projections.
        side = 2.0 * distance * math.tan(0.5 * sum(fov_range) / 2.0)
        n = max(1, math.ceil(density * target_weights.sum() / (side * side)))
        cameras = sample_local_cameras(mesh, target_weights, n, rng, **cams).cameras
        target = render_patches(mesh, caster, cameras)
        texels = texel_map(mesh, texture.shape[0])
        projections = [project_texels(texels, c, g) for c, g in
                       zip(cameras, target.gbuffers, strict=True)]
        # 4. Nearest (source, rotation) by geometry; targets without a descriptor drop out.
        best = match(normal_statistics(target.normals, target.coverage, grid),
                     normal_statistics(source.normals, source.coverage, grid))[:, 0]
        keep = np.flatnonzero(best >= 0)
        # 5. Copy, blend, write into unknown texels.
        colour, weight = blend(source.albedo[best[keep]], source.known[best[keep]],
                               [projections[i] for i in keep], window)
        write = unseen.reshape(-1)[colour.texels] & (weight >= _MIN_WEIGHT)
        flat, done = out.reshape(-1, 3), filled.reshape(-1)
        flat[colour.texels[write]] = colour.colour[write]
        done[colour.texels[write]] = True
    # 6. Holes and padding from the nearest known or written texel.
    if not filled.all():
        out = np.where(filled[..., None], out, nearest_known(out, filled))
    return keep_known(texture, known, out)


def match(target: Features, source: Features, k: int = 1,
          allowed: np.ndarray | None = None) -> np.ndarray:
    """For each target patch, the k source patches with the nearest descriptors, nearest first.

    target  : Features (B, L, D), valid (B, L); source : Features (S, L, D), valid (S, L)
    allowed : (B, S) bool, the sources each target may take (default: all)
    returns : (B, k) int64 source indices, -1 where fewer than k sources compete and in every
              column of a target without a valid location. The distance is the mean over the
              locations valid in both of the squared difference, each dimension divided by
              its standard deviation over the valid source locations; only allowed pairs
              sharing at least half the target's valid locations compete (the allowed source
              sharing most, alone, when none does)
    """
    t, s = target.vectors.astype(np.float64), source.vectors.astype(np.float64)
    mt, ms = target.valid.astype(np.float64), source.valid.astype(np.float64)
    if t.shape[1:] != s.shape[1:] or mt.shape != t.shape[:2] or ms.shape != s.shape[:2]:
        raise ValueError(
            f"target and source descriptors must share (L, D), got {t.shape} and {s.shape}: "
            "compute both with one descriptor and grid"
        )
    b = len(t)
    allowed = np.ones((b, len(s)), bool) if allowed is None else np.asarray(allowed, bool)
    if allowed.shape != (b, len(s)):
        raise ValueError(f"allowed must be (targets, sources) = {(b, len(s))}, got "
                         f"{allowed.shape}")
    spread = s[source.valid].std(axis=0) if source.valid.any() else np.ones(s.shape[2])
    t, s = t / np.maximum(spread, 1e-6), s / np.maximum(spread, 1e-6)
    # 1. Masked sums of squared differences as matrix products:
    #    sum_l mt ms |t - s|^2 = (mt |t|^2) ms^T + mt (ms |s|^2)^T - 2 (mt t)(ms s)^T
    t_sq, s_sq = (t**2).sum(axis=2), (s**2).sum(axis=2)
    cross = (t * mt[..., None]).reshape(b, -1) @ (s * ms[..., None]).reshape(len(s), -1).T
    total = np.maximum((mt * t_sq) @ ms.T + mt @ (ms * s_sq).T - 2.0 * cross, 0.0)
    shared = np.where(allowed, mt @ ms.T, -1.0)  # (B, S) locations valid in both
    # 2. Mean over shared locations among pairs sharing enough; else the most shared.
    enough = shared >= np.maximum(_MIN_SHARED * mt.sum(axis=1, keepdims=True), 1.0)
    distance = np.where(enough, total / np.maximum(shared, 1.0), np.inf)
    order = np.argsort(distance, axis=1, kind="stable")[:, :k]
    best = np.where(np.isfinite(np.take_along_axis(distance, order, 1)), order, -1)
    if best.shape[1] < k:
        best = np.pad(best, ((0, 0), (0, k - best.shape[1])), constant_values=-1)
    fallback = ~enough.any(axis=1) & (shared.max(axis=1, initial=-1.0) >= 0)
    best[fallback, 0] = np.argmax(shared[fallback], axis=1)
    best[~target.valid.any(axis=1)] = -1
    return best.astype(np.int64)


class PriorSources(NamedTuple):
    """The source patches of `geometry_prior`, each in four quarter turns (rotation-major:
    index r * count + s), described once.

    albedo   : (4S, H, W, 3) float32 ; known : (4S, H, W) float32 {0, 1}
    features : `normal_statistics` of the turned patches at `grid`
    count    : S, the unturned sources
    """

    albedo: np.ndarray
    known: np.ndarray
    features: Features
    count: int


def prior_sources(albedo: np.ndarray, known: np.ndarray, normals: np.ndarray,
                  coverage: np.ndarray, grid: int = 8) -> PriorSources:
    """Turn and describe S source patches ((S, H, W, 3) / (S, H, W) arrays) for
    `geometry_prior`."""
    turned = [(np.rot90(albedo, r, axes=(1, 2)), np.rot90(known, r, axes=(1, 2)),
               _turn_frame(np.rot90(normals, r, axes=(1, 2)), r),
               np.rot90(coverage, r, axes=(1, 2))) for r in range(4)]
    a, k, n, c = (np.concatenate(parts).astype(np.float32) for parts in zip(*turned, strict=True))
    return PriorSources(a, k, normal_statistics(n, c, grid), len(albedo))


def geometry_prior(target: Features, sources: PriorSources, k: int,
                   allowed: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per target patch, the mean known albedo of its k nearest sources by geometry (`match`
    over every turn of every source), pixel for pixel in the target's frame: the texture the
    geometry suggests where a patch is not known.

    target  : `normal_statistics` of the B targets at the sources' grid
    allowed : (B, S) bool, the (unturned) sources each target may take (default: all)
    returns : prior (B, H, W, 3) float32 (0 where no copy is known) and weight (B, H, W)
              float32 in [0, 1], the share of the k copies known at the pixel
    """
    if k < 1:
        raise ValueError(f"geometry_prior needs k >= 1 sources per target, got {k}")
    turned = None if allowed is None else np.tile(np.asarray(allowed, bool), (1, 4))
    best = match(target, sources.features, k, turned)  # (B, k)
    idx = np.maximum(best, 0)
    known = sources.known[idx] * (best >= 0)[..., None, None]  # (B, k, H, W)
    total = (sources.albedo[idx] * known[..., None]).sum(axis=1)
    mass = known.sum(axis=1)
    prior = total / np.maximum(mass, 1e-6)[..., None]
    return prior.astype(np.float32), (mass / k).astype(np.float32)


def blend(
    albedo: np.ndarray,
    known: np.ndarray,
    projections: list[TexelProjection],
    window: float,
) -> tuple[TexelValues, np.ndarray]:
    """Fuse target predictions into texels.

    albedo      : (B, H, W, 3) float predicted albedo per target (the matched sources)
    known       : (B, H, W) {0, 1} pixels of the predictions that are known
    projections : B texel projections of the targets' cameras
    window      : Gaussian window's standard deviation, in half patch sides
    returns     : the fused `TexelValues` (colour (n, 3) = weighted mean of the known
                  predictions) and (n,) float32 the summed known-pixel weight per texel
    """
    _, h, w = known.shape
    y = (np.arange(h) + 0.5 - h / 2) / (h / 2)
    x = (np.arange(w) + 0.5 - w / 2) / (w / 2)
    gauss = np.exp(-0.5 * (y[:, None] ** 2 + x[None, :] ** 2) / window**2)
    k = (np.asarray(known, dtype=np.float32) * gauss.astype(np.float32))[..., None]
    images = np.concatenate([np.asarray(albedo, dtype=np.float32) * k, k], axis=3)
    fused = fuse_patches(images, projections)
    mass = fused.colour[:, 3]
    colour = fused.colour[:, :3] / np.maximum(mass, 1e-12)[:, None]
    return fused._replace(colour=colour.astype(np.float32)), (mass * fused.weight)


def _face_known_fraction(
    face_id: np.ndarray, mapped: np.ndarray, known: np.ndarray, n_faces: int
) -> np.ndarray:
    """(F,) float64 fraction of each face's texels that are known, NaN for faces with none."""
    ids = face_id[mapped]
    total = np.bincount(ids, minlength=n_faces).astype(np.float64)
    hits = np.bincount(ids, weights=known[mapped], minlength=n_faces)
    with np.errstate(invalid="ignore", divide="ignore"):
        return hits / total


def _face_weights(areas: np.ndarray, fraction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(F,) float64 source and target face weights.

    areas    : (F,) float face areas; fraction : (F,) known fraction of each face's texels (NaN
               for faces without texels)
    source   : area of the fully known faces; when none is, of the faces at least half as
               known as the best-known one
    target   : area of the unknown texels: area x (1 - fraction), 0 for faces without texels
    """
    f = np.nan_to_num(fraction, nan=0.0)
    best = f >= (1.0 if f.max() >= 1.0 else 0.5 * f.max())
    source = np.where(best & (f > 0), areas, 0.0)
    if not source.sum() > 0:  # those faces have no area: any face with known texels will do
        source = np.where(f > 0, np.maximum(areas, 1e-12), 0.0)
    target = np.where(np.isfinite(fraction), areas * (1.0 - f), 0.0)
    return source, target


def _usable(patches: Patches) -> Patches:
    """The patches with at least `_MIN_SOURCE_KNOWN` of their covered pixels known (all of
    them when none qualifies)."""
    covered = patches.coverage.sum(axis=(1, 2))
    keep = patches.known.sum(axis=(1, 2)) >= _MIN_SOURCE_KNOWN * np.maximum(covered, 1.0)
    keep &= covered > 0
    if not keep.any():
        return patches
    idx = np.flatnonzero(keep)
    return patches._replace(
        albedo=patches.albedo[idx], known=patches.known[idx], coverage=patches.coverage[idx],
        normals=patches.normals[idx], positions=patches.positions[idx], material=None,
        gbuffers=[patches.gbuffers[i] for i in idx], cameras=[patches.cameras[i] for i in idx])


def _rotations(patches: Patches) -> Patches:
    """The S patches turned by 0, 90, 180 and 270 degrees counter-clockwise in the image plane:
    4S patches, rotation-major (index r * S + s). Camera-frame normals turn with the image:
    a quarter turn maps (x, y, z) to (-y, x, z), and so do relative positions. A turned patch
    keeps the gbuffer and camera of the unturned one, so it must not be back-projected."""
    albedo, known, coverage, normals, positions = [], [], [], [], []
    for r in range(4):
        albedo.append(np.rot90(patches.albedo, r, axes=(1, 2)))
        known.append(np.rot90(patches.known, r, axes=(1, 2)))
        coverage.append(np.rot90(patches.coverage, r, axes=(1, 2)))
        normals.append(_turn_frame(np.rot90(patches.normals, r, axes=(1, 2)), r))
        positions.append(_turn_frame(np.rot90(patches.positions, r, axes=(1, 2)), r))
    return patches._replace(
        albedo=np.concatenate(albedo), known=np.concatenate(known),
        coverage=np.concatenate(coverage), normals=np.concatenate(normals),
        positions=np.concatenate(positions), material=None,
        gbuffers=patches.gbuffers * 4, cameras=patches.cameras * 4)



def _turn_frame(v: np.ndarray, turns: int) -> np.ndarray:
    """Camera-frame vectors (..., 3) of an image turned by `turns` quarter turns: each maps
    (x, y, z) to (-y, x, z)."""
    for _ in range(turns % 4):
        v = np.stack([-v[..., 1], v[..., 0], v[..., 2]], axis=-1)
    return v
