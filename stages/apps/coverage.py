"""Cameras over a surface and what they cover, in faces and in texels; the greedy camera choice.

- `candidate_cameras`: local cameras (the paper's c-hat) spread over the whole surface, or over
  selected faces, by area: as many as make each surface point seen `density` times on average.
- `camera_set`: renders each camera's geometry buffer once and keeps what the applications need:
  the face-by-camera visibility matrix (sparse pixel counts, from the buffers' face ids) and
  each camera's `TexelProjection`, the texels it would back-project into (the test of
  `stages.geometry.backproject.backproject`: facing, visible, on a trusted pixel).
- `extra_cameras`: closer cameras on faces that the others miss (small faces, faces in
  crevices), one face at a time.
- `greedy_batches`: batches of cameras, each adding the most texture still wanted; optionally
  each overlapping texture already completed by a least fraction (completion: 20%) and no two of
  a batch sharing a texel (completion's rejection of overlapping targets).

Texel sets are flat indices row * T + col into a (T, T) texture.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy import sparse

from stages.geometry.backproject import TexelSurface, backproject_texels, texel_surface
from stages.geometry.cameras import Camera
from stages.geometry.mesh import Mesh
from stages.geometry.raycast import GBuffer, RayCaster, render_gbuffers
from stages.geometry.sampling import sample_local_cameras
from stages.geometry.uvraster import UVRaster, rasterize_uv


@dataclass(frozen=True)
class CameraSettings:
    """Local cameras of fill and completion (the paper's evaluation settings by default)."""

    resolution: int = 64  # patch side in pixels (the model's patch size)
    distance: float = 0.25  # camera distance from the surface, unit-cube units (paper: 0.25)
    fov_range: tuple[float, float] = (0.4, 0.8)  # vertical field of view, radians (paper)
    density: float = 4.0  # candidate views per surface point, on average
    extra_rounds: int = 2  # rounds of extra cameras on faces still missed
    extra_distance_scale: float = 0.5  # extra cameras sit this much closer
    max_extra: int = 256  # extra cameras per round at most

    def __post_init__(self) -> None:
        if self.resolution < 1 or not self.distance > 0 or not self.density > 0:
            raise ValueError(
                f"need resolution >= 1, distance > 0 and density > 0, got {self.resolution}, "
                f"{self.distance}, {self.density}"
            )
        lo, hi = self.fov_range
        if not 0.0 < lo <= hi < math.pi:
            raise ValueError(f"fov_range must satisfy 0 < low <= high < pi, got {self.fov_range}")
        if self.extra_rounds < 0 or self.max_extra < 1 or not self.extra_distance_scale > 0:
            raise ValueError(
                "need extra_rounds >= 0, max_extra >= 1 and extra_distance_scale > 0, got "
                f"{self.extra_rounds}, {self.max_extra}, {self.extra_distance_scale}"
            )

    @property
    def footprint_area(self) -> float:
        """Surface area one camera sees at the mid field of view (a square of side 2 d tan)."""
        side = 2.0 * self.distance * math.tan(0.5 * sum(self.fov_range) / 2.0)
        return side * side


class TexelMap(NamedTuple):
    """The texels of a (T, T) texture of one mesh and their surface points.

    raster    : `rasterize_uv(mesh, T)`
    surface   : `texel_surface(mesh, raster)`, covered texels in flat order
    faces     : (n,) int64 face of each texel of `surface`
    neighbors : (F, F) scipy.sparse CSR bool, faces sharing a vertex position (self included)
    """

    raster: UVRaster
    surface: TexelSurface
    faces: np.ndarray
    neighbors: sparse.csr_array

    @property
    def size(self) -> int:
        """T."""
        return self.surface.size

    @property
    def mapped(self) -> np.ndarray:
        """(T, T) bool, texels some face maps to."""
        return self.raster.mask


class TexelProjection(NamedTuple):
    """The texels one camera back-projects into.

    texels : (n,) int64 flat texel indices (row * T + col), ascending
    pixels : (n, 2) float32 continuous pixel coordinates (x right, y down) the texels read
    weight : (n,) float32 blending weight cos ** power of the view angle
    """

    texels: np.ndarray
    pixels: np.ndarray
    weight: np.ndarray


class CameraSet(NamedTuple):
    """Cameras with what they see.

    cameras     : C cameras
    projections : C texel projections
    visibility  : (F, C) scipy.sparse CSC int32 matrix, pixels of face f in camera c
    """

    cameras: list[Camera]
    projections: list[TexelProjection]
    visibility: sparse.csc_array


class GreedyBatches(NamedTuple):
    """Output of `greedy_batches`.

    batches  : camera index arrays, in the order to run them
    overlaps : per batch, (k,) float64 overlap of each camera with completed texture when chosen
    relaxed  : cameras chosen below `min_overlap` because no camera reached it
    done     : (T * T,) bool completed texels after all batches
    """

    batches: list[np.ndarray]
    overlaps: list[np.ndarray]
    relaxed: int
    done: np.ndarray


def texel_map(mesh: Mesh, size: int) -> TexelMap:
    """Rasterise `mesh`'s UVs at (size, size) and compute the covered texels' surface points."""
    raster = rasterize_uv(mesh, size)
    surface = texel_surface(mesh, raster)
    faces = raster.face_id.reshape(-1)[surface.index].astype(np.int64)
    _, weld = np.unique(mesh.vertices, axis=0, return_inverse=True)
    n = len(mesh.faces)
    incidence = sparse.csr_array(
        (
            np.ones(3 * n, dtype=np.int32),
            (np.repeat(np.arange(n), 3), weld.reshape(-1)[mesh.faces.reshape(-1)]),
        ),
        shape=(n, int(weld.max()) + 1),
    )
    neighbors = (incidence @ incidence.T).astype(bool).tocsr()
    return TexelMap(raster, surface, faces, neighbors)


def candidate_cameras(
    mesh: Mesh,
    rng: np.random.Generator,
    settings: CameraSettings,
    faces: np.ndarray | None = None,
) -> list[Camera]:
    """Local cameras over the surface (or over `faces`), placed by area.

    faces   : optional (k,) int face indices to restrict the cameras to
    returns ceil(density * area / footprint_area) cameras (at least 1)
    """
    weights = mesh.face_areas.copy()
    if faces is not None:
        keep = np.zeros(len(weights), dtype=bool)
        keep[np.asarray(faces, dtype=np.int64)] = True
        weights[~keep] = 0.0
    area = float(weights.sum())
    if not area > 0:
        raise ValueError("the faces to cover have no area: select faces with non-zero area")
    n = max(1, math.ceil(settings.density * area / settings.footprint_area))
    return _local(mesh, weights, n, rng, settings, settings.distance)


def extra_cameras(
    mesh: Mesh, faces: np.ndarray, rng: np.random.Generator, settings: CameraSettings
) -> list[Camera]:
    """Closer cameras (distance x extra_distance_scale) on missed faces: one on each face of
    non-zero area, whatever its size (`max_extra` faces drawn at random when there are more)."""
    faces = np.unique(np.asarray(faces, dtype=np.int64))
    faces = faces[mesh.face_areas[faces] > 0]
    if len(faces) > settings.max_extra:
        faces = np.sort(rng.choice(faces, settings.max_extra, replace=False))
    distance = settings.distance * settings.extra_distance_scale
    cameras = []
    for face in faces:
        weights = np.zeros(len(mesh.faces))
        weights[face] = 1.0
        cameras += _local(mesh, weights, 1, rng, settings, distance)
    return cameras


_CHUNK = 128  # cameras whose geometry buffers `camera_set` renders together


def camera_set(
    mesh: Mesh, caster: RayCaster, texels: TexelMap, cameras: Sequence[Camera]
) -> CameraSet:
    """Render each camera's geometry buffer and keep its visibility column and texel projection."""
    cameras = list(cameras)
    projections, face_ids = [], []
    for start in range(0, len(cameras), _CHUNK):  # a chunk's buffers at a time in memory
        chunk = cameras[start : start + _CHUNK]
        for camera, g in zip(chunk, render_gbuffers(mesh, chunk, caster), strict=True):
            projections.append(project_texels(texels, camera, g))
            face_ids.append(g.face_id.copy())
    return CameraSet(list(cameras), projections, visibility_matrix(face_ids, len(mesh.faces)))


def merge(a: CameraSet, b: CameraSet) -> CameraSet:
    """The cameras of `a` followed by those of `b`."""
    return CameraSet(
        a.cameras + b.cameras,
        a.projections + b.projections,
        sparse.hstack([a.visibility, b.visibility], format="csc"),
    )


def visibility_matrix(face_ids: Sequence[np.ndarray], n_faces: int) -> sparse.csc_array:
    """Face-by-camera visibility: (F, C) CSC int32, entry (f, c) = pixels of face f in view c.

    face_ids : C (H, W) int face-id images (`GBuffer.face_id`, -1 background)
    """
    empty = np.zeros(0, dtype=np.int64)
    rows, cols, counts = [empty], [empty], [empty]  # so that no camera gives an empty matrix
    for c, ids in enumerate(face_ids):
        hit = np.asarray(ids)[np.asarray(ids) >= 0]
        faces, n = np.unique(hit, return_counts=True)
        if len(faces) and faces[-1] >= n_faces:
            raise ValueError(f"face ids reach {faces[-1]} but the mesh has {n_faces} faces")
        rows.append(faces)
        cols.append(np.full(len(faces), c))
        counts.append(n)
    data = np.concatenate(counts).astype(np.int32)
    index = (np.concatenate(rows), np.concatenate(cols))
    matrix = sparse.coo_array((data, index), shape=(n_faces, len(face_ids)))
    return matrix.tocsc()


def unseen_faces(visibility: sparse.csc_array, faces: np.ndarray) -> np.ndarray:
    """The faces among `faces` ((k,) int) that no camera of the visibility matrix sees."""
    faces = np.asarray(faces, dtype=np.int64)
    seen = np.asarray(visibility.sum(axis=1)).reshape(-1) > 0
    return faces[~seen[faces]]


def project_texels(texels: TexelMap, camera: Camera, gbuffer: GBuffer) -> TexelProjection:
    """The texels `camera` back-projects into, with the pixel each reads and its weight.

    Only texels of the faces hit in `gbuffer` and of their neighbours (faces too small to hold a
    pixel centre) are tested. The pixel coordinates come from back-projecting the image of
    pixel-centre coordinates, so they pass exactly the tests (and the edge clamping) of
    `backproject`.
    """
    n_faces = len(texels.raster.faces)
    hit = np.zeros(n_faces, dtype=bool)
    hit[gbuffer.face_id[gbuffer.mask]] = True
    seen = texels.neighbors @ hit
    pick = np.flatnonzero(seen[texels.faces])
    s = texels.surface
    subset = TexelSurface(
        s.size, s.index[pick], s.points[:, pick], s.normals[:, pick], s.n_dot_p[pick], s.p_sq[pick]
    )
    h, w = camera.height, camera.width
    cols, rows = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    coords = np.stack([cols, rows], axis=2).astype(np.float32)
    part = backproject_texels(subset, camera, gbuffer, coords)
    return TexelProjection(part.texel, part.values, part.weight)


def greedy_batches(
    projections: Sequence[TexelProjection],
    done: np.ndarray,
    wanted: np.ndarray,
    batch_size: int,
    *,
    min_overlap: float = 0.0,
    disjoint: bool = False,
    min_new_fraction: float = 0.05,
    used: np.ndarray | None = None,
) -> GreedyBatches:
    """Greedy batches of cameras that add texture.

    projections      : C texel projections (`camera_set`)
    done             : (T * T,) bool texels already completed (known or written)
    wanted           : (T * T,) bool texels to fill; a camera's new texture is its wanted texels
                       not done yet
    batch_size       : cameras per batch at most
    min_overlap      : least fraction of a camera's texels already done when it is chosen (a
                       camera below it is taken, one per batch and counted in `relaxed`, only
                       when no camera reaches it)
    disjoint         : no two cameras of a batch share a texel (otherwise each pick counts only
                       texels the batch's earlier picks do not cover)
    min_new_fraction : a camera must add at least this fraction of its texels (and one texel)
    used             : optional (C,) bool cameras not to choose again (updated in place)
    A chosen camera marks all its texels done: its batch writes every wanted texel it reaches.
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    done = np.asarray(done, dtype=bool).copy()
    wanted = np.asarray(wanted, dtype=bool)
    if done.shape != wanted.shape or done.ndim != 1:
        raise ValueError(
            f"done and wanted must be flat (T * T,) masks, got {done.shape} and {wanted.shape}"
        )
    c = len(projections)
    used = np.zeros(c, dtype=bool) if used is None else used
    sizes = np.array([len(p.texels) for p in projections], dtype=np.int64)
    used |= sizes == 0
    if c == 0 or used.all():
        return GreedyBatches([], [], 0, done)
    texels = np.concatenate([p.texels for p in projections])
    owner = np.repeat(np.arange(c), sizes)
    least_new = np.maximum(1, np.ceil(min_new_fraction * sizes))

    def counts() -> tuple[np.ndarray, np.ndarray]:
        state = done[texels]
        new = np.bincount(owner, weights=wanted[texels] & ~state, minlength=c)
        overlap = np.bincount(owner, weights=state, minlength=c) / np.maximum(sizes, 1)
        return new, overlap

    batches, overlaps, relaxed = [], [], 0
    while True:
        new, overlap = counts()
        useful = ~used & (new >= least_new)
        if not useful.any():
            break
        eligible = useful & (overlap >= min_overlap)
        if not eligible.any():  # nothing reaches the overlap: the best-connected camera alone
            pick = int(np.flatnonzero(useful)[np.argmax(overlap[useful])])
            batches.append(np.array([pick]))
            overlaps.append(overlap[[pick]])
            used[pick] = True
            done[projections[pick].texels] = True
            relaxed += 1
            continue
        chosen: list[int] = []
        claimed = np.zeros_like(done)
        order = np.flatnonzero(eligible)[np.argsort(-new[eligible], kind="stable")]
        for cam in order:
            if len(chosen) == batch_size:
                break
            t = projections[cam].texels
            if disjoint and claimed[t].any():
                continue
            # without disjointness, count only what the batch's earlier picks leave
            if not disjoint and np.count_nonzero(wanted[t] & ~done[t]) < least_new[cam]:
                continue
            chosen.append(int(cam))
            claimed[t] = True
            if not disjoint:
                done[t] = True
        batch = np.array(chosen)
        batches.append(batch)
        overlaps.append(overlap[batch])
        used[batch] = True
        for cam in batch:
            done[projections[cam].texels] = True
    return GreedyBatches(batches, overlaps, relaxed, done)


def _local(
    mesh: Mesh,
    weights: np.ndarray,
    n: int,
    rng: np.random.Generator,
    settings: CameraSettings,
    distance: float,
) -> list[Camera]:
    return sample_local_cameras(
        mesh,
        weights,
        n,
        rng,
        distance_range=(distance, distance),
        fov_range=settings.fov_range,
        resolution=settings.resolution,
    ).cameras
