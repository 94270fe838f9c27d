"""Camera samplers: global cameras around the unit cube and the paper's local cameras on faces.

Global cameras (paper 3.2, "sample n global cameras around M") sit on a sphere around the origin,
spread evenly by a Fibonacci lattice over an elevation band and turned by a random azimuth, at the
distance where a sphere of `frame_radius` fills the field of view. Local cameras (paper 3.2, the
sampling of c-hat) pick a face by weight, a uniform point p in it, up = v - p for a random corner
v, and sit at p + d n along the interpolated vertex normal n, looking at p.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from stages.geometry.cameras import Camera
from stages.geometry.mesh import Mesh

_GOLDEN_ANGLE = math.pi * (3.0 - math.sqrt(5.0))
# Circumradius of the unit cube centred at the origin: every working mesh fits in it.
UNIT_CUBE_RADIUS = 0.5 * math.sqrt(3.0)


class LocalCameras(NamedTuple):
    """Local cameras and where they were sampled (all arrays row-aligned with `cameras`).

    cameras   : n cameras, each at points[i] + distances[i] * normals[i] looking at points[i]
    faces     : (n,) int64 sampled face index
    bary      : (n, 3) float64 barycentrics of the point in that face
    points    : (n, 3) float64 world point looked at (the image centre)
    normals   : (n, 3) float64 unit interpolated vertex normal at the point
    distances : (n,) float64 camera distance from the point (= the depth of the point)
    fov_y     : (n,) float64 vertical field of view, radians
    """

    cameras: list[Camera]
    faces: np.ndarray
    bary: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    distances: np.ndarray
    fov_y: np.ndarray


def sample_global_cameras(
    n: int,
    rng: np.random.Generator,
    elevation_range: tuple[float, float] = (math.radians(-45.0), math.radians(75.0)),
    fov_y: float = math.radians(40.0),
    resolution: int = 512,
    frame_radius: float = UNIT_CUBE_RADIUS,
) -> list[Camera]:
    """n cameras around the origin, evenly covering an elevation band, looking at the origin.

    n               : number of cameras (>= 1)
    rng             : randomness for the lattice's azimuth offset (the only random choice)
    elevation_range : (low, high) radians above the XZ plane, within (-pi/2, pi/2); directions
                      are uniform in area over the band (Fibonacci lattice in sin(elevation))
    fov_y           : vertical field of view, radians (square images, so also horizontal)
    resolution      : image width = height in pixels
    frame_radius    : radius of the origin-centred sphere that must fit in view; the unit cube's
                      circumsphere by default, so any working mesh is fully framed
    returns         : cameras with up = +Y, at distance frame_radius / sin(fov_y / 2)
    """
    if isinstance(n, bool) or int(n) != n or n < 1:
        raise ValueError(f"n must be a positive integer number of cameras, got {n!r}")
    low, high = (float(e) for e in elevation_range)
    if not -math.pi / 2 < low <= high < math.pi / 2:
        raise ValueError(
            f"elevation_range must satisfy -pi/2 < low <= high < pi/2 radians, got "
            f"{elevation_range!r}: at the poles the +Y up vector is parallel to the view"
        )
    if not 0.0 < fov_y < math.pi:
        raise ValueError(f"fov_y must be in (0, pi) radians, got {fov_y!r}")
    if not frame_radius > 0.0:
        raise ValueError(f"frame_radius must be > 0, got {frame_radius!r}")
    distance = frame_radius / math.sin(fov_y / 2.0)
    i = np.arange(int(n)) + 0.5
    sin_e = math.sin(low) + (math.sin(high) - math.sin(low)) * i / n
    cos_e = np.sqrt(1.0 - sin_e**2)
    azimuth = i * _GOLDEN_ANGLE + rng.uniform(0.0, 2.0 * math.pi)
    directions = np.stack([cos_e * np.sin(azimuth), sin_e, cos_e * np.cos(azimuth)], axis=1)
    return [
        Camera(tuple(distance * d), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), fov_y, resolution, resolution)
        for d in directions
    ]


def visible_pixel_counts(
    face_id: np.ndarray, n_faces: int, known: np.ndarray | None = None
) -> np.ndarray:
    """Pixels per face in a view.

    face_id : (H, W) int face index per pixel, -1 background (`GBuffer.face_id`)
    n_faces : number of faces of the mesh
    known   : optional (H, W) bool or float alpha; only pixels with known > 0 count (e.g. the
              albedo view's known region)
    returns : (n_faces,) int64
    """
    ids = np.asarray(face_id)
    keep = ids >= 0
    if known is not None:
        k = np.asarray(known)
        if k.shape != ids.shape:
            raise ValueError(f"known must match face_id's shape {ids.shape}, got {k.shape}")
        keep &= k > 0
    if keep.any() and ids[keep].max() >= n_faces:
        raise ValueError(f"face_id holds {ids[keep].max()} but the mesh has {n_faces} faces")
    return np.bincount(ids[keep].astype(np.int64), minlength=n_faces)


def face_sampling_weights(face_areas: np.ndarray, visible_pixel_counts: np.ndarray) -> np.ndarray:
    """The paper's heuristic face weights omega: prefer faces that are both large and well seen.

    face_areas           : (F,) float surface areas (`Mesh.face_areas`)
    visible_pixel_counts : (F,) int pixels of each face in the view (`visible_pixel_counts`)
    returns              : (F,) float64 summing to 1, the geometric mean sqrt(area * pixels)
                           normalised (sampling by area alone is uniform over the surface,
                           by pixels alone uniform over the image; the mean balances both);
                           all zeros when no face is visible
    """
    area = np.asarray(face_areas, dtype=np.float64)
    pixels = np.asarray(visible_pixel_counts, dtype=np.float64)
    if area.ndim != 1 or pixels.shape != area.shape:
        raise ValueError(
            f"face_areas and visible_pixel_counts must both be (F,), got {area.shape} and "
            f"{pixels.shape}"
        )
    if np.any(area < 0) or np.any(pixels < 0):
        raise ValueError("face_areas and visible_pixel_counts must be non-negative")
    w = np.sqrt(area * pixels)
    total = w.sum()
    return w / total if total > 0 else w


def sample_local_cameras(
    mesh: Mesh,
    weights: np.ndarray,
    n: int,
    rng: np.random.Generator,
    distance_range: tuple[float, float] = (0.25, 0.25),
    fov_range: tuple[float, float] = (0.4, 0.8),
    resolution: int = 64,
) -> LocalCameras:
    """The paper's local cameras: n close-up views of points sampled on the surface by weight.

    mesh           : working mesh (world frame)
    weights        : (F,) float non-negative face weights (`face_sampling_weights`), not all 0
    n              : number of cameras
    rng            : randomness for faces, points, up corners, distances and fields of view
    distance_range : (low, high) camera distance along the normal, uniform (paper: d = 0.25)
    fov_range      : (low, high) vertical field of view in radians, uniform (paper: 0.4-0.8)
    resolution     : image width = height in pixels (64 is the default patch size)
    """
    w = np.asarray(weights, dtype=np.float64)
    if w.shape != (len(mesh.faces),):
        raise ValueError(
            f"weights must be (F,) = ({len(mesh.faces)},), got {w.shape}: pass "
            "face_sampling_weights(mesh.face_areas, counts)"
        )
    if np.any(w < 0) or not np.all(np.isfinite(w)) or w.sum() <= 0:
        raise ValueError(
            "weights must be finite, non-negative and not all zero (no face is visible in "
            "this view): skip the view or pass weights with some visible face"
        )
    if isinstance(n, bool) or int(n) != n or n < 0:
        raise ValueError(f"n must be a non-negative integer, got {n!r}")
    d_lo, d_hi = (float(x) for x in distance_range)
    f_lo, f_hi = (float(x) for x in fov_range)
    if not 0.0 < d_lo <= d_hi:
        raise ValueError(f"distance_range must satisfy 0 < low <= high, got {distance_range!r}")
    if not 0.0 < f_lo <= f_hi < math.pi:
        raise ValueError(f"fov_range must satisfy 0 < low <= high < pi, got {fov_range!r}")
    n = int(n)

    # 1. Face by weight, uniform point in it (square-root warp of the unit square).
    faces = rng.choice(len(w), size=n, p=w / w.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    bary = np.stack([1.0 - s, s * (1.0 - r2), s * r2], axis=1)
    corners = mesh.vertices[mesh.faces[faces]]  # (n, 3, 3)
    points = np.einsum("nk,nkc->nc", bary, corners)

    # 2. Interpolated vertex normal at the point (face normal where it cancels out).
    normals = np.einsum("nk,nkc->nc", bary, mesh.vertex_normals[mesh.faces[faces]])
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    normals = np.where(
        length > 1e-12, normals / np.maximum(length, 1e-300), mesh.face_normals[faces]
    )

    # 3. up = v - p for a random corner v; if that corner lies (nearly) on the normal axis,
    #    take the corner farthest off it.
    pick = rng.integers(0, 3, size=n)
    ups = corners - points[:, None, :]  # (n, 3, 3)
    off_axis = np.linalg.norm(np.cross(ups, normals[:, None, :]), axis=2)
    bad = off_axis[np.arange(n), pick] < 1e-9 * np.maximum(off_axis.max(axis=1), 1e-300)
    pick = np.where(bad, off_axis.argmax(axis=1), pick)
    up = ups[np.arange(n), pick]

    # 4. Distance and field of view.
    distances = rng.uniform(d_lo, d_hi, size=n)
    fovs = rng.uniform(f_lo, f_hi, size=n)
    positions = points + distances[:, None] * normals
    cameras = [
        Camera(tuple(positions[i]), tuple(points[i]), tuple(up[i]), fovs[i], resolution, resolution)
        for i in range(n)
    ]
    return LocalCameras(cameras, faces.astype(np.int64), bary, points, normals, distances, fovs)
