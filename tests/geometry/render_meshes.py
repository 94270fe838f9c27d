"""Test meshes for the rendering tests: a UV sphere, a UV-mapped plane, and the shared meshes
(spot, fish) normalised into the unit cube."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh
from PIL import Image

from stages.geometry.mesh import Mesh


def uv_sphere(n_lat: int = 48, n_lon: int = 96, radius: float = 0.5) -> Mesh:
    """Latitude-longitude sphere centred at the origin with a seam at longitude 0 and UVs
    (u = longitude / 2 pi, v = 1 at the north pole +Y). Seam and pole copies share exact
    positions, so vertex normals are welded across them."""
    theta = np.pi * np.arange(n_lat + 1) / n_lat
    phi = 2.0 * np.pi * np.arange(n_lon + 1) / n_lon
    th, ph = np.meshgrid(theta, phi, indexing="ij")
    pos = np.stack([np.sin(th) * np.sin(ph), np.cos(th), np.sin(th) * np.cos(ph)], axis=-1)
    pos[:, -1] = pos[:, 0]  # seam copies bit-identical
    pos[0] = (0.0, 1.0, 0.0)
    pos[-1] = (0.0, -1.0, 0.0)
    uv = np.stack([ph / (2.0 * np.pi), 1.0 - th / np.pi], axis=-1)
    idx = np.arange((n_lat + 1) * (n_lon + 1)).reshape(n_lat + 1, n_lon + 1)
    a, b = idx[:-1, :-1], idx[1:, :-1]
    c, d = idx[1:, 1:], idx[:-1, 1:]
    # (a, b, c) is degenerate in the bottom row (b, c are the south pole), (a, c, d) in the top
    faces = np.concatenate(
        [
            np.stack([a, b, c], axis=-1)[:-1].reshape(-1, 3),
            np.stack([a, c, d], axis=-1)[1:].reshape(-1, 3),
        ]
    )
    v = pos.reshape(-1, 3) * radius
    # orient counter-clockwise seen from outside
    tri = v[faces]
    outward = np.einsum(
        "nc,nc->n", np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), tri.mean(axis=1)
    )
    faces[outward < 0] = faces[outward < 0][:, ::-1]
    return Mesh(v, faces, uv.reshape(-1, 2))


def grid_plane(
    n: int = 8, size: float = 1.0, mirrored: bool = False, normal_map: np.ndarray | None = None
) -> Mesh:
    """Square in the z = 0 plane facing +Z, side `size`, centred at the origin, uv = (x, y) /
    size + 0.5 (mirrored: u = 0.5 - x / size, a mirrored UV chart)."""
    s = np.linspace(-size / 2, size / 2, n + 1)
    x, y = np.meshgrid(s, s, indexing="xy")
    v = np.stack([x, y, np.zeros_like(x)], axis=-1).reshape(-1, 3)
    u = 0.5 - v[:, 0] / size if mirrored else v[:, 0] / size + 0.5
    uv = np.stack([u, v[:, 1] / size + 0.5], axis=1)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    faces = np.concatenate(
        [np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)]
    )
    return Mesh(v, faces, uv, normal_map=normal_map)


def load_shared(folder: Path, name: str) -> tuple[Mesh, np.ndarray]:
    """A shared test mesh normalised into the unit cube centred at the origin, and its texture
    as float32 (H, W, 3) in [0, 1] (the PNG's values, not linearised)."""
    tm = trimesh.load(folder / name / f"{name}.obj", process=False)
    v = np.asarray(tm.vertices, dtype=np.float64)
    lo, hi = v.min(axis=0), v.max(axis=0)
    v = (v - (lo + hi) / 2) / (hi - lo).max()
    mesh = Mesh(v, np.asarray(tm.faces), np.asarray(tm.visual.uv))
    texture = (
        np.asarray(
            Image.open(folder / name / f"{name}_texture.png").convert("RGB"), dtype=np.float32
        )
        / 255.0
    )
    return mesh, texture


def smooth_texture(size: int, seed: int = 0) -> np.ndarray:
    """(size, size, 3) float32 band-limited colour texture in [0, 1] that tiles (sums of a few
    low-frequency sinusoids with integer periods)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size] / size
    out = np.full((size, size, 3), 0.5)
    for _ in range(6):
        kx, ky = rng.integers(1, 6, size=2)
        phase = rng.uniform(0, 2 * np.pi)
        amp = rng.uniform(0.03, 0.08, size=3)
        out += amp * np.sin(2 * np.pi * (kx * xx + ky * yy) + phase)[..., None]
    return np.clip(out, 0.0, 1.0).astype(np.float32)
