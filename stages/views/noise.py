"""Deterministic, vectorised 3D noise over points: gradient (Perlin) noise, its fractal sum (fBm)
and cellular (Worley) distances.

A `NoiseField` holds every random table; it is drawn once from a seed or generator, and the noise
functions are pure functions of (field, points). Points are in any frame; one noise cell is one
unit, so scale the points to set the feature size.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

_TABLE = 256  # lattice hash period
_MAX_OCTAVES = 16
_PERLIN_BOUND = np.sqrt(3.0) / 2.0  # max |noise| of 3D Perlin noise with unit gradients


class NoiseField(NamedTuple):
    """The random tables behind one noise field.

    permutation : (512,) int64, a permutation of 0..255 repeated twice (lattice hash)
    gradients   : (256, 3) float64 unit gradient vectors, indexed by hash
    jitter      : (256, 3) float64 in [0, 1), cellular feature point inside each cell, by hash
    shifts      : (16, 3) float64, per-octave domain offsets so fBm octaves decorrelate
    """

    permutation: np.ndarray
    gradients: np.ndarray
    jitter: np.ndarray
    shifts: np.ndarray


def noise_field(seed: int | np.random.Generator) -> NoiseField:
    """Draw the tables of a noise field from an integer seed or a generator (which it advances)."""
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    permutation = rng.permutation(_TABLE)
    gradients = rng.standard_normal((_TABLE, 3))
    gradients /= np.linalg.norm(gradients, axis=1, keepdims=True)
    return NoiseField(
        permutation=np.concatenate([permutation, permutation]).astype(np.int64),
        gradients=gradients,
        jitter=rng.random((_TABLE, 3)),
        shifts=rng.uniform(-100.0, 100.0, (_MAX_OCTAVES, 3)),
    )


def gradient_noise(field: NoiseField, points: np.ndarray) -> np.ndarray:
    """Perlin gradient noise (quintic fade, unit random gradients).

    points  : (N, 3) float, one lattice cell per unit
    returns (N,) float64 in [-1, 1] (0 on lattice points, standard deviation about 0.25)
    """
    p = _points(points)
    cell = np.floor(p)
    frac = (p - cell).T  # (3, N)
    x, y, z = (cell.astype(np.int64) & 255).T
    u, v, w = frac * frac * frac * (frac * (frac * 6.0 - 15.0) + 10.0)
    perm, (gx, gy, gz) = field.permutation, field.gradients.T

    # Hash the 8 corners level by level (the table is doubled, so i + 1 needs no wrap), dot
    # each corner's gradient with the offset from it, and blend along z, then y, then x.
    blend_y = []
    for dx in (0, 1):
        hx = perm[x + dx]
        blend_z = []
        for dy in (0, 1):
            hxy = perm[hx + y + dy]
            corners = []
            for dz in (0, 1):
                h = perm[hxy + z + dz]
                corners.append(
                    gx[h] * (frac[0] - dx) + gy[h] * (frac[1] - dy) + gz[h] * (frac[2] - dz)
                )
            blend_z.append(corners[0] + w * (corners[1] - corners[0]))
        blend_y.append(blend_z[0] + v * (blend_z[1] - blend_z[0]))
    c = blend_y[0] + u * (blend_y[1] - blend_y[0])
    return np.clip(c / _PERLIN_BOUND, -1.0, 1.0)


def fbm(
    field: NoiseField,
    points: np.ndarray,
    octaves: int = 4,
    lacunarity: float = 2.0,
    gain: float = 0.5,
) -> np.ndarray:
    """Fractal Brownian motion: a sum of gradient noise octaves at growing frequency.

    points     : (N, 3) float, the first octave has one lattice cell per unit
    octaves    : 1..16 octaves; octave i has frequency lacunarity^i and amplitude gain^i
    returns (N,) float64 in [-1, 1] (the sum is divided by the total amplitude)
    """
    if not 1 <= octaves <= _MAX_OCTAVES:
        raise ValueError(f"octaves must be in 1..{_MAX_OCTAVES}, got {octaves}")
    p = _points(points)
    total = np.zeros(len(p))
    norm = 0.0
    for i in range(octaves):
        amplitude = gain**i
        total += amplitude * gradient_noise(field, p * lacunarity**i + field.shifts[i])
        norm += amplitude
    return total / norm


def cellular_noise(field: NoiseField, points: np.ndarray) -> np.ndarray:
    """Worley noise: distances to the nearest and second-nearest feature point, one feature point
    jittered inside each unit cell.

    points  : (N, 3) float, one cell per unit
    returns (N, 2) float64, columns F1 <= F2, in cell units (F1 in [0, sqrt(3)]); F2 - F1 is near
            0 on cell borders, so it draws scale-like cells
    """
    p = _points(points)
    cell = np.floor(p).astype(np.int64)
    f1 = np.full(len(p), np.inf)
    f2 = np.full(len(p), np.inf)
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                neighbour = cell + np.array([dx, dy, dz])
                feature = neighbour + field.jitter[_hash(field, neighbour)]
                d = np.linalg.norm(feature - p, axis=1)
                f2 = np.where(d < f1, f1, np.minimum(f2, d))
                f1 = np.minimum(f1, d)
    return np.column_stack([f1, f2])


def _points(points: np.ndarray) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {p.shape}")
    return p


def _hash(field: NoiseField, cell: np.ndarray) -> np.ndarray:
    """(N,) int64 in 0..255 for integer lattice coordinates (N, 3); `& 255` also wraps negatives."""
    perm = field.permutation
    h = perm[cell[:, 0] & 255]
    h = perm[h + (cell[:, 1] & 255)]
    return perm[h + (cell[:, 2] & 255)]
