"""Procedural meshes with strong geometric self-similarity, for tests, benchmarks and the smoke DAG.

Each shape is a function `(rng, resolution, ...) -> ShapeMesh` with analytic UVs: charts laid out
by hand in [0, 1]^2 with a margin between them, seams split into separate vertices (as
`stages.geometry.mesh.Mesh` wants), every chart counter-clockwise (positive UV area) and faces
counter-clockwise seen from outside. Positions coincide exactly across seams, so welding by
position gives a closed surface. `resolution` sets the tessellation; the default of each shape
gives 2-4k faces and takes a few milliseconds. The `rng` draws the placement of bumps, spines,
scales and creases; the same seed gives the same mesh, bit for bit.

- `bumpy_sphere`: sphere with a few dozen smooth random bumps (cube-sphere, 6 charts).
- `urchin`: sphere with many sharp spines of similar shape (cube-sphere, 6 charts).
- `creased_torus`: torus whose tube has sharp helical creases (2 charts).
- `scaled_cylinder`: capped cylinder covered in overlapping scales (side + 2 cap charts).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

_MARGIN = 0.01  # UV gap around every chart (about 10 texels at 1024^2)


class ShapeMesh(NamedTuple):
    """vertices (V, 3) float64 (about [-1, 1]^3, +Y up), faces (F, 3) int64, uv (V, 2) float64."""

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray


def bumpy_sphere(
    rng: np.random.Generator,
    resolution: int = 16,
    *,
    bumps: int = 40,
    height: float = 0.1,
) -> ShapeMesh:
    """Unit sphere plus `bumps` Gaussian bumps of random direction, width (0.15-0.3 rad) and
    height (0.3-1 x `height`). 12 * resolution^2 faces."""
    centres = _random_directions(rng, bumps)
    widths = rng.uniform(0.15, 0.3, bumps)
    heights = height * rng.uniform(0.3, 1.0, bumps)

    def radius(d: np.ndarray) -> np.ndarray:
        angle = np.arccos(np.clip(d @ centres.T, -1.0, 1.0))
        return 1.0 + (heights * np.exp(-((angle / widths) ** 2))).sum(axis=1)

    return _cube_sphere(resolution, radius)


def urchin(
    rng: np.random.Generator,
    resolution: int = 16,
    *,
    spines: int = 48,
    length: float = 0.4,
    width: float = 0.14,
) -> ShapeMesh:
    """Unit sphere with `spines` conical spines (near-uniform directions with random jitter, length
    0.7-1 x `length`, angular half-width `width` rad); overlapping spines take the taller.
    12 * resolution^2 faces."""
    centres = _fibonacci_directions(spines) + rng.normal(0.0, 0.15, (spines, 3))
    centres /= np.linalg.norm(centres, axis=1, keepdims=True)
    lengths = length * rng.uniform(0.7, 1.0, spines)

    def radius(d: np.ndarray) -> np.ndarray:
        angle = np.arccos(np.clip(d @ centres.T, -1.0, 1.0))
        profile = np.clip(1.0 - angle / width, 0.0, None) ** 2
        return 1.0 + (lengths * profile).max(axis=1)

    return _cube_sphere(resolution, radius)


def creased_torus(
    rng: np.random.Generator,
    resolution: int = 16,
    *,
    creases: int = 6,
    depth: float = 0.25,
    tube: float = 0.35,
) -> ShapeMesh:
    """Torus (major radius 1, tube radius `tube`) whose tube cross-section has `creases` sharp
    ridges (r = tube * (1 - depth * |sin(creases * (phi + twist * theta) / 2)|)), twisting
    helically around the ring with a random phase and twist. 2 charts, each half the ring.
    12 * resolution^2 faces."""
    phase = rng.uniform(0.0, 2.0 * np.pi)
    twist = rng.choice([-2.0, -1.0, 1.0, 2.0]) * 2.0 / creases  # whole turns keep the ring closed
    n_major, n_minor = 4 * resolution, 3 * resolution // 2
    halves = []
    for half in range(2):
        theta = np.linspace(half * np.pi, (half + 1) * np.pi, n_major // 2 + 1)
        phi = np.linspace(0.0, 2.0 * np.pi, n_minor + 1)
        t, p = np.meshgrid(theta, phi, indexing="ij")
        r = tube * (1.0 - depth * np.abs(np.sin(creases * (p + twist * t + phase) / 2.0)))
        ring = 1.0 + r * np.cos(p)
        points = np.stack([ring * np.cos(t), r * np.sin(p), -ring * np.sin(t)], axis=-1)
        box = (_MARGIN, _MARGIN + half * 0.5, 1.0 - _MARGIN, 0.5 * (half + 1) - _MARGIN)
        halves.append(_grid_chart(points, box))
    return _weld(_concatenate(halves))


def scaled_cylinder(
    rng: np.random.Generator,
    resolution: int = 16,
    *,
    rows: int = 10,
    per_row: int = 14,
    height: float = 0.06,
) -> ShapeMesh:
    """Cylinder (radius 0.5, y in [-1, 1], capped) whose side is covered by `rows` x `per_row`
    overlapping scales on a staggered lattice: each scale rises towards its lower edge and ends
    in a sharp step where it overlaps the next row (random size and height jitter). Charts: the
    side and two caps. About 14 * resolution^2 faces."""
    n_theta, n_y, n_rings = 3 * resolution, 2 * resolution, max(2, resolution // 4)
    jitter_size = rng.uniform(0.85, 1.15, (rows + 2, per_row))
    jitter_height = rng.uniform(0.6, 1.0, (rows + 2, per_row))
    theta = np.linspace(0.0, 2.0 * np.pi, n_theta + 1)
    y = np.linspace(-1.0, 1.0, n_y + 1)
    t, yy = np.meshgrid(theta, y, indexing="ij")
    bump = _scales(t, yy, rows, per_row, height, jitter_size, jitter_height)
    taper = np.clip((1.0 - np.abs(yy)) / 0.1, 0.0, 1.0)  # rims stay round to meet the caps
    rho = 0.5 + bump * taper
    side_points = np.stack([rho * np.cos(t), yy, -rho * np.sin(t)], axis=-1)
    side = _grid_chart(side_points, (_MARGIN, 0.36, 1.0 - _MARGIN, 1.0 - _MARGIN))
    caps = [
        _cap(theta, n_rings, top, (0.34 * i + _MARGIN, _MARGIN, 0.34 * i + 0.32 - _MARGIN, 0.32))
        for i, top in enumerate((True, False))
    ]
    return _weld(_concatenate([side, *caps]))


SHAPES = {
    "bumpy_sphere": bumpy_sphere,
    "urchin": urchin,
    "creased_torus": creased_torus,
    "scaled_cylinder": scaled_cylinder,
}
"""Shape name -> generator, for mesh sources named in a DAG (e.g. `procedural:urchin`)."""


def _random_directions(rng: np.random.Generator, n: int) -> np.ndarray:
    d = rng.normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _fibonacci_directions(n: int) -> np.ndarray:
    """(n, 3) near-uniform unit directions on a Fibonacci lattice."""
    k = np.arange(n) + 0.5
    y = 1.0 - 2.0 * k / n
    azimuth = np.pi * (1.0 + 5**0.5) * k
    r = np.sqrt(1.0 - y**2)
    return np.stack([r * np.cos(azimuth), y, r * np.sin(azimuth)], axis=1)


# Cube faces as (normal, right, up) with right x up = normal, so charts are CCW from outside.
_CUBE_FACES = (
    ((1, 0, 0), (0, 0, -1), (0, 1, 0)),
    ((-1, 0, 0), (0, 0, 1), (0, 1, 0)),
    ((0, 1, 0), (1, 0, 0), (0, 0, -1)),
    ((0, -1, 0), (1, 0, 0), (0, 0, 1)),
    ((0, 0, 1), (1, 0, 0), (0, 1, 0)),
    ((0, 0, -1), (-1, 0, 0), (0, 1, 0)),
)


def _cube_sphere(resolution: int, radius) -> ShapeMesh:
    """Sphere from a cube with an equal-angle grid of `resolution`^2 quads per face, displaced to
    `radius(direction)`; the six faces are charts in a 3 x 2 grid of UV cells."""
    if resolution < 1:
        raise ValueError(f"resolution must be >= 1, got {resolution}")
    s = np.tan(np.linspace(-np.pi / 4, np.pi / 4, resolution + 1))
    s[0], s[-1] = -1.0, 1.0  # exact cube edges, so seam vertices coincide
    a, b = np.meshgrid(s, s, indexing="ij")
    charts = []
    for i, (normal, right, up) in enumerate(_CUBE_FACES):
        cube = np.asarray(normal) + a[..., None] * np.asarray(right) + b[..., None] * np.asarray(up)
        direction = cube / np.linalg.norm(cube, axis=-1, keepdims=True)
        points = direction * radius(direction.reshape(-1, 3)).reshape(a.shape)[..., None]
        col, row = i % 3, i // 3
        box = (
            col / 3 + _MARGIN,
            row / 2 + _MARGIN,
            (col + 1) / 3 - _MARGIN,
            (row + 1) / 2 - _MARGIN,
        )
        charts.append(_grid_chart(points, box))
    return _weld(_concatenate(charts))


def _grid_chart(points: np.ndarray, box: tuple[float, float, float, float]) -> ShapeMesh:
    """A chart from an (n_u + 1, n_v + 1, 3) grid of points: uv linear in the grid indices over
    box = (u0, v0, u1, v1); each quad split into two CCW triangles."""
    n_u, n_v = points.shape[0] - 1, points.shape[1] - 1
    u = np.linspace(box[0], box[2], n_u + 1)
    v = np.linspace(box[1], box[3], n_v + 1)
    uu, vv = np.meshgrid(u, v, indexing="ij")
    index = np.arange((n_u + 1) * (n_v + 1)).reshape(n_u + 1, n_v + 1)
    a, b = index[:-1, :-1].ravel(), index[1:, :-1].ravel()
    c, d = index[1:, 1:].ravel(), index[:-1, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return ShapeMesh(points.reshape(-1, 3), faces, np.stack([uu.ravel(), vv.ravel()], axis=1))


def _cap(theta: np.ndarray, n_rings: int, top: bool, box) -> ShapeMesh:
    """A flat disc of radius 0.5 at y = +-1 meeting the side's rim vertices (same theta), as
    rings of quads around a centre fan; uv is the disc seen from outside, fitted into box."""
    rho = np.linspace(0.0, 0.5, n_rings + 1)[1:]
    t, r = np.meshgrid(theta[:-1], rho, indexing="ij")  # (n_theta, n_rings), the seam is closed
    n_theta = len(theta) - 1
    y = 1.0 if top else -1.0
    ring_points = np.stack([r * np.cos(t), np.full_like(r, y), -r * np.sin(t)], axis=-1)
    points = np.concatenate([[[0.0, y, 0.0]], ring_points.reshape(-1, 3)])
    # uv seen from outside: top (x, -z), bottom (x, z); centred in the box.
    plane = points[:, [0, 2]] * np.array([1.0, -1.0 if top else 1.0])
    half = (box[2] - box[0]) / 2
    uv = np.array([box[0] + half, box[1] + half]) + plane * (half / 0.5)
    ring = 1 + np.arange(n_theta * n_rings).reshape(n_theta, n_rings)
    nxt = np.roll(ring, -1, axis=0)
    fan = np.stack([np.zeros(n_theta, np.int64), ring[:, 0], nxt[:, 0]], axis=1)
    a, b, c, d = ring[:, :-1].ravel(), ring[:, 1:].ravel(), nxt[:, 1:].ravel(), nxt[:, :-1].ravel()
    faces = np.concatenate([fan, np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return ShapeMesh(points, _counter_clockwise(faces, uv), uv)


def _scales(t, y, rows, per_row, height, jitter_size, jitter_height) -> np.ndarray:
    """Radial offset of overlapping scales at side coordinates (theta, y): per scale, a disc
    profile rising towards its lower edge; where scales overlap the higher one shows, so each
    scale's raised lower edge lies over the row below like roof tiles."""
    dy = 2.0 / rows
    dt = 2.0 * np.pi / per_row
    best = np.zeros_like(t)
    row0 = np.floor((y + 1.0) / dy).astype(np.int64)
    for drow in (-1, 0, 1):
        row = np.clip(row0 + drow, -1, rows)
        shift = 0.5 * (row % 2)
        col0 = np.round(t / dt - shift).astype(np.int64)
        for dcol in (-1, 0, 1):
            col = col0 + dcol
            size = jitter_size[row + 1, col % per_row]
            centre_t = (col + shift) * dt
            centre_y = -1.0 + (row + 0.5) * dy
            lu = (t - centre_t) / (0.75 * dt * size)
            lv = (y - centre_y) / (0.9 * dy * size)
            inside = np.clip(1.0 - lu**2 - lv**2, 0.0, None)
            rise = np.clip(0.5 - 0.5 * lv, 0.0, 1.0)  # higher towards the lower edge
            value = height * jitter_height[row + 1, col % per_row] * np.sqrt(inside) * rise
            best = np.maximum(best, value)
    return best


def _counter_clockwise(faces: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Faces reordered to positive UV area."""
    t = uv[faces]
    e1, e2 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    flip = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] < 0
    return np.where(flip[:, None], faces[:, ::-1], faces)


def _concatenate(charts: list[ShapeMesh]) -> ShapeMesh:
    offsets = np.cumsum([0] + [len(c.vertices) for c in charts])
    return ShapeMesh(
        np.concatenate([c.vertices for c in charts]),
        np.concatenate([c.faces + o for c, o in zip(charts, offsets, strict=False)]).astype(
            np.int64
        ),
        np.concatenate([c.uv for c in charts]),
    )


def _weld(mesh: ShapeMesh) -> ShapeMesh:
    """Make seam copies of a position bit-identical (they differ in the last bits from different
    evaluation orders); vertices stay split for their UVs."""
    key = np.round(mesh.vertices / 1e-9).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    return ShapeMesh(mesh.vertices[first][inverse.reshape(-1)], mesh.faces, mesh.uv)
