"""Geometry buffers R_g: per-pixel face, barycentrics, depth, positions, normals and UVs by Embree
ray casting.

`RayCaster(mesh)` builds the Embree scene and a per-face table of the attributes to interpolate
(vertex normal, UV and, with a normal map, tangent) once per mesh; `render_gbuffer` casts one ray
per pixel centre (or s x s per pixel with supersampling), takes positions and depth from the hit
distance and interpolates the table at the hits. Frames are those of `stages.geometry.cameras`.
`render_gbuffers` renders many cameras of one size at once (patch cameras: their rays go to
Embree in bands of whole cameras), bit for bit what `render_gbuffer` gives each.

Per-ray work is channel-major (C, n) and done in bands of rows: numpy broadcasts an (n,) factor
over (C, n) rows many times faster than over (n, C) columns, and small reused temporaries avoid
the page faults that dominated whole-image passes.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import cv2
import numpy as np
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh

from stages.geometry.cameras import Camera, stacked_rays
from stages.geometry.mesh import Mesh
from stages.geometry.tangents import apply_normal_map, vertex_tangents
from stages.geometry.texture import sample_texture


class GBuffer(NamedTuple):
    """Geometry buffer of one view. Background pixels hold face_id -1, depth inf, zeros elsewhere.

    face_id        : (H, W) int32 index of the face hit, -1 for background
    bary           : (H, W, 3) float32 barycentrics of the hit in that face's corner order
    depth          : (H, W) float32 camera-space depth along -Z (not the ray length), inf
                     for background
    position       : (H, W, 3) float32 world position of the hit
    normal_world   : (H, W, 3) float32 unit shading normal, world frame: interpolated vertex
                     normals, with the tangent-space normal map applied when the mesh has one
                     (not flipped towards the camera on back faces)
    normal_cam     : (H, W, 3) float32 the same normal in the camera frame (facing the camera
                     is +Z)
    rel_position   : (H, W, 3) float32 position minus the world point of the anchor pixel,
                     rotated into the camera frame (no translation, no scaling)
    uv             : (H, W, 2) float32 interpolated UV (not wrapped; may leave [0, 1])
    mask           : (H, W) bool, pixel centre hit the mesh
    anchor         : (row, col) of the pixel rel_position is relative to: the camera's centre
                     pixel when it is covered, else the nearest covered pixel; (-1, -1) when no
                     pixel is covered (rel_position is then all zero)
    centre_covered : whether the centre pixel is covered (False: anchor moved, or no hit at all)
    uv_samples     : (H, W, S, 2) float32 UV of each of the S = s * s subsamples of a pixel
                     (S = 1 without supersampling), for anti-aliased texture lookups
    sample_mask    : (H, W, S) bool, subsample hit the mesh

    With supersampling (s > 1, odd) face_id, bary, depth, uv and mask are those of the
    pixel-centre subsample, while position, normal_world, normal_cam and rel_position are
    box-filtered: averaged over the pixel's covered subsamples (normals renormalised), and
    non-zero wherever `coverage` > 0.
    """

    face_id: np.ndarray
    bary: np.ndarray
    depth: np.ndarray
    position: np.ndarray
    normal_world: np.ndarray
    normal_cam: np.ndarray
    rel_position: np.ndarray
    uv: np.ndarray
    mask: np.ndarray
    anchor: tuple[int, int]
    centre_covered: bool
    uv_samples: np.ndarray
    sample_mask: np.ndarray

    @property
    def coverage(self) -> np.ndarray:
        """(H, W) float32 fraction of covered subsamples (the mask as 0/1 without supersampling)."""
        return self.sample_mask.mean(axis=2, dtype=np.float32)


def cpu_threads() -> int:
    """Threads a stage's own parallel work may use: OMP_NUM_THREADS, which gloss sets to a
    run's CPU slots, else every CPU."""
    return int(os.environ.get("OMP_NUM_THREADS") or os.cpu_count() or 1)


class RayCaster:
    """Embree scene and interpolation table of one mesh; build once, render many views.

    mesh    : the `Mesh` to cast against; `render_gbuffer` must get this same object
    threads : threads for ray queries (Embree runs them without the GIL); default
              OMP_NUM_THREADS, which gloss sets to a run's CPU slots, else every CPU. Results
              do not depend on it.
    """

    def __init__(self, mesh: Mesh, threads: int | None = None) -> None:
        if len(mesh.faces) == 0:
            raise ValueError("mesh has no faces: nothing to ray cast; check prepare_mesh's report")
        if threads is not None and threads < 1:
            raise ValueError(f"threads must be at least 1, got {threads}")
        self.mesh = mesh
        self.threads = threads or cpu_threads()
        self._pool: ThreadPoolExecutor | None = None
        self._scene = rtcore_scene.EmbreeScene()
        TriangleMesh(
            self._scene,
            np.ascontiguousarray(mesh.vertices, dtype=np.float32),
            np.ascontiguousarray(mesh.faces, dtype=np.int32),
        )
        normals = mesh.vertex_normals
        columns = [normals, mesh.uv]
        if mesh.normal_map is not None:
            columns.append(vertex_tangents(mesh.vertices, mesh.faces, mesh.uv, normals))
        corners = np.concatenate(columns, axis=1)[mesh.faces]  # (F, 3, K)
        # Per face, [value at corner 0 | difference to corner 1 | difference to corner 2], so a
        # hit at Embree's (u, v) interpolates as row[:K] + u row[K:2K] + v row[2K:]. The extra
        # zero row F is what misses (face -1) read.
        k = corners.shape[2]
        table = np.zeros((len(mesh.faces) + 1, 3 * k), dtype=np.float32)
        table[:-1, :k] = corners[:, 0]
        table[:-1, k : 2 * k] = corners[:, 1] - corners[:, 0]
        table[:-1, 2 * k :] = corners[:, 2] - corners[:, 0]
        self._table = table

    def intersect(self, origins: np.ndarray, directions: np.ndarray,
                  threaded: bool = True) -> dict[str, np.ndarray]:
        """Closest hits of rays (n, 3) float32 (origins may be a broadcast view), on the
        caster's threads unless `threaded` is False (a caller already on one of them).

        returns Embree's arrays: primID (n,) int32 face (-1: miss), u, v (n,) float32 (the hit
        is (1 - u - v) p0 + u p1 + v p2), tfar (n,) float32 ray parameter of the hit
        """
        n = len(directions)
        parts = min(self.threads, n // _MIN_THREAD_RAYS) if threaded else 1
        if parts < 2:
            return self._scene.run(origins, directions, output=1)
        cuts = np.linspace(0, n, parts + 1).astype(int)
        chunks = self.map(
            lambda a, b: self._scene.run(origins[a:b], directions[a:b], output=1),
            cuts[:-1], cuts[1:])
        return {name: np.concatenate([c[name] for c in chunks]) for name in chunks[0]}

    def map(self, fn: Callable, *args: Iterable) -> list:
        """`[fn(*a) for a in zip(*args)]` on the caster's threads (Embree and most of numpy
        and OpenCV run without the GIL); `fn` must not call `map` itself."""
        if self._pool is None:
            self._pool = ThreadPoolExecutor(self.threads, thread_name_prefix="embree")
        return list(self._pool.map(fn, *args))

    def interpolate(self, face_id: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """(K, n) float32 channel-major attributes at hits (zero where face_id is -1): rows
        0-2 vertex normal (not renormalised), 3-4 uv, 5-8 tangent with sign (normal map only)."""
        # Gathering whole rows then transposing with OpenCV is ~10x faster than gathering
        # from channel-major tables; the arithmetic is then in place on contiguous rows.
        rows = cv2.transpose(np.take(self._table, face_id, axis=0, mode="wrap"))
        k = rows.shape[0] // 3
        base, du, dv = rows[:k], rows[k : 2 * k], rows[2 * k :]
        du *= u
        dv *= v
        base += du
        base += dv
        return base


def render_gbuffer(mesh: Mesh, camera: Camera, caster: RayCaster, supersample: int = 1) -> GBuffer:
    """R_g: render the geometry buffer of `mesh` seen by `camera`.

    mesh        : the working mesh (world frame)
    camera      : the view; the buffer is (camera.height, camera.width)
    caster      : `RayCaster(mesh)` for this same mesh object
    supersample : odd s >= 1; s x s rays per pixel, with box-filtered float images (see GBuffer)
    """
    return render_gbuffers(mesh, [camera], caster, supersample)[0]


def render_gbuffers(
    mesh: Mesh, cameras: Sequence[Camera], caster: RayCaster, supersample: int = 1
) -> list[GBuffer]:
    """`render_gbuffer` of each of `cameras` (all of one size), bit for bit, with the rays of
    small cameras cast together: one Embree call per band of rays instead of one per camera
    (patch cameras of 32 px render ~3x faster this way)."""
    if caster.mesh is not mesh:
        raise ValueError(
            "caster was built for a different mesh: build RayCaster(mesh) once per mesh and "
            "pass it together with that mesh"
        )
    s = supersample
    if isinstance(s, bool) or int(s) != s or s < 1 or s % 2 == 0:
        raise ValueError(
            f"supersample must be an odd integer >= 1 (the pixel centre must be one of the "
            f"subsamples), got {supersample!r}: use 1, 3 or 5"
        )
    s = int(s)
    cams = list(cameras)
    sizes = {(c.height, c.width) for c in cams}
    if len(sizes) > 1:
        raise ValueError(f"cameras rendered together must be of one size, got {sorted(sizes)}")
    if not cams:
        return []
    h, w = cams[0].height, cams[0].width

    # 1. Cast and shade in bands: of pixel rows within a camera of at least _BAND_RAYS rays,
    #    else of whole cameras (camera b's rows are b h .. (b + 1) h of one tall image).
    rays = stacked_rays(cams, s)
    out = _Buffers(len(cams) * h, w, s)
    per_camera = h * w * s * s
    if per_camera >= _BAND_RAYS:
        rows = max(1, _BAND_RAYS // (w * s * s))
        bands = [(b * h + r0, b * h + min(h, r0 + rows))
                 for b in range(len(cams)) for r0 in range(0, h, rows)]
    else:
        k = _BAND_RAYS // per_camera
        bands = [(b * h, min(len(cams), b + k) * h) for b in range(0, len(cams), k)]
    #    Several bands run one per thread, each casting on its own, so that the shading
    #    runs beside the casting; one band casts on every thread.
    per_thread = len(bands) > 1 and caster.threads > 1

    def band(r0: int, r1: int) -> None:
        sub = slice(r0 * s, r1 * s)
        parts = [(cams[b], slice((max(r0, b * h) - r0) * s * s * w,
                                 (min(r1, (b + 1) * h) - r0) * s * s * w))
                 for b in range(r0 // h, (r1 - 1) // h + 1)]
        samples = _shade(
            mesh, parts, caster, rays.origins[sub].reshape(-1, 3),
            rays.directions[sub].reshape(-1, 3), threaded=not per_thread,
        )
        out.write(samples, r0, r1)

    if per_thread:
        caster.map(band, *zip(*bands, strict=True))
    else:
        for r0, r1 in bands:
            band(r0, r1)

    # 2. Positions relative to the anchor pixel, in the camera frame.
    buffers = []
    for b, camera in enumerate(cams):
        own = slice(b * h, (b + 1) * h)
        anchor, centre_covered = _anchor(out.mask[own], camera.centre_pixel)
        if anchor[0] < 0:
            rel = np.zeros((h, w, 3), dtype=np.float32)
        else:
            rot = camera.rotation
            point = out.anchor_point((anchor[0] + b * h, anchor[1]))
            affine = np.concatenate([rot, -rot @ point[:, None]], axis=1)
            # zero where uncovered: cv2.copyTo into a fresh (zeroed) array, ~30x a masked store
            rel = cv2.copyTo(cv2.transform(out.position[own], affine.astype(np.float32)),
                             out.covered[own].view(np.uint8))
        buffers.append(GBuffer(
            face_id=out.face_id[own],
            bary=out.bary[own],
            depth=out.depth[own],
            position=out.position[own],
            normal_world=out.normal_world[own],
            normal_cam=out.normal_cam[own],
            rel_position=rel,
            uv=out.uv[own],
            mask=out.mask[own],
            anchor=anchor,
            centre_covered=centre_covered,
            uv_samples=out.uv_samples[own],
            sample_mask=out.sample_mask[own],
        ))
    return buffers


# Rays per band of `render_gbuffer` (~16 floats of temporaries each).
_BAND_RAYS = 1 << 14
# Fewest rays per thread of `RayCaster.intersect` (below, one call costs less than a hand-off).
_MIN_THREAD_RAYS = 1 << 12


class _Samples(NamedTuple):
    """Per-ray results of one band, channel-major (C, n); background rays hold zeros."""

    hit: np.ndarray  # (n,) bool
    face: np.ndarray  # (n,) int32, -1 background
    depth: np.ndarray  # (n,) float32, inf background
    bary: np.ndarray  # (3, n)
    position: np.ndarray  # (3, n)
    normal: np.ndarray  # (3, n) world frame
    normal_cam: np.ndarray  # (3, n)
    uv: np.ndarray  # (2, n)


def _shade(
    mesh: Mesh,
    parts: list[tuple[Camera, slice]],
    caster: RayCaster,
    origins: np.ndarray,
    directions: np.ndarray,
    threaded: bool,
) -> _Samples:
    """Cast rays (n, 3) and compute every per-ray quantity of the buffer; `parts` names the
    camera of each slice of the rays."""
    hits = caster.intersect(origins, directions, threaded)
    face, u, v, t = hits["primID"], hits["u"], hits["v"], hits["tfar"]
    hit = face >= 0
    hit_f = hit.astype(np.float32)
    attrs = caster.interpolate(face, u, v)
    uv = attrs[3:5]
    if mesh.normal_map is None:
        normal = attrs[0:3]
        normal /= np.maximum(np.sqrt(np.sum(normal**2, axis=0)), 1e-30)
    else:
        tangent_space = sample_texture(mesh.normal_map, uv.T)
        normal = np.ascontiguousarray(apply_normal_map(attrs[0:3].T, attrs[5:9].T, tangent_space).T)
    d = np.ascontiguousarray(directions.T)
    t *= hit_f
    depth = np.empty_like(t)
    normal_cam = np.empty_like(normal)
    for camera, rays in parts:  # the camera-frame products one camera at a time
        rot = camera.rotation.astype(np.float32)
        depth[rays] = t[rays] * (rot[2] @ -np.ascontiguousarray(d[:, rays]))
        normal_cam[:, rays] = rot @ np.ascontiguousarray(normal[:, rays])
    position = d
    position *= t
    for camera, rays in parts:
        position[:, rays] += np.asarray(camera.position, dtype=np.float32)[:, None]
    depth[~hit] = np.inf
    position *= hit_f
    bary = np.stack([1.0 - u - v, u, v])
    bary *= hit_f
    return _Samples(hit, face, depth, bary, position, normal, normal_cam, uv)


class _Buffers:
    """The (H, W, ...) output arrays of `render_gbuffer`, filled band by band."""

    def __init__(self, h: int, w: int, s: int) -> None:
        f32 = np.float32
        self.s = s
        self.face_id = np.empty((h, w), dtype=np.int32)
        self.depth = np.empty((h, w), dtype=f32)
        self.mask = np.empty((h, w), dtype=bool)
        self.covered = self.mask if s == 1 else np.empty((h, w), dtype=bool)
        self.bary, self.position, self.normal_world, self.normal_cam = (
            np.empty((h, w, 3), dtype=f32) for _ in range(4)
        )
        self.uv = np.empty((h, w, 2), dtype=f32)
        if s == 1:
            self.uv_samples = self.uv[:, :, None]
            self.sample_mask = self.mask[:, :, None]
        else:
            self.uv_samples = np.empty((h, w, s * s, 2), dtype=f32)
            self.sample_mask = np.empty((h, w, s * s), dtype=bool)
        self._centre_position = self.position if s == 1 else np.empty((h, w, 3), dtype=f32)

    def anchor_point(self, anchor: tuple[int, int]) -> np.ndarray:
        """(3,) world point of the anchor pixel's centre sample."""
        return self._centre_position[anchor]

    def write(self, x: _Samples, r0: int, r1: int) -> None:
        """Reduce a band's samples (pixel rows r0:r1) to pixels: centre sample for discrete
        fields, box filter over covered subsamples for the float images."""
        s, rows, w = self.s, r1 - r0, self.face_id.shape[1]

        def grouped(a: np.ndarray) -> np.ndarray:  # (..., n) -> (..., rows, s, w, s)
            return a.reshape(*a.shape[:-1], rows, s, w, s)

        def centre(a: np.ndarray) -> np.ndarray:
            return grouped(a)[..., s // 2, :, s // 2]

        band = slice(r0, r1)
        self.face_id[band] = centre(x.face)
        self.depth[band] = centre(x.depth)
        self.mask[band] = centre(x.hit)
        self.bary[band] = _hwc(centre(x.bary))
        self.uv[band] = _hwc(centre(x.uv))
        if s == 1:
            for dst, a in (
                (self.position, x.position),
                (self.normal_world, x.normal),
                (self.normal_cam, x.normal_cam),
            ):
                dst[band] = _hwc(centre(a))
            return
        self._centre_position[band] = _hwc(centre(x.position))
        hits = grouped(x.hit)
        self.covered[band] = hits.any(axis=(-3, -1))
        count = np.maximum(hits.sum(axis=(-3, -1), dtype=np.float32), 1.0)
        for dst, a, unit in (
            (self.position, x.position, False),
            (self.normal_world, x.normal, True),
            (self.normal_cam, x.normal_cam, True),
        ):
            mean = grouped(a).sum(axis=(-3, -1)) / count
            if unit:
                mean /= np.maximum(np.sqrt(np.sum(mean**2, axis=0)), 1e-30)
            dst[band] = _hwc(mean)
        self.uv_samples[band] = grouped(x.uv).transpose(1, 3, 2, 4, 0).reshape(rows, w, s * s, 2)
        self.sample_mask[band] = hits.transpose(0, 2, 1, 3).reshape(rows, w, s * s)


def _hwc(a: np.ndarray) -> np.ndarray:
    """(C, h, w) channel-major -> contiguous (h, w, C) (cv2.merge: ~10x numpy's transpose)."""
    return cv2.merge([np.ascontiguousarray(c) for c in a])


def _anchor(mask: np.ndarray, centre: tuple[int, int]) -> tuple[tuple[int, int], bool]:
    if mask[centre]:
        return centre, True
    rows, cols = np.nonzero(mask)
    if len(rows) == 0:
        return (-1, -1), False
    k = int(np.argmin((rows - centre[0]) ** 2 + (cols - centre[1]) ** 2))
    return (int(rows[k]), int(cols[k])), False
