"""Tangent frames from UVs and tangent-space normal mapping.

Tangent space (the convention of glTF and of `Mesh.normal_map`): +X along increasing u (the
tangent T), +Y along increasing v (the bitangent B; v = 0 is the bottom image row), +Z out of the
surface along the shading normal N. A per-vertex handedness sign w makes B = w * (N x T), so
mirrored UV charts (negative UV area, w = -1) are mapped correctly.
"""

from __future__ import annotations

import numpy as np


def vertex_tangents(
    vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray, normals: np.ndarray
) -> np.ndarray:
    """Per-vertex tangents with handedness, from the UV parametrisation (Lengyel's method).

    vertices : (V, 3) float, world frame
    faces    : (F, 3) int
    uv       : (V, 2) float
    normals  : (V, 3) float unit vertex normals, world frame
    returns  : (V, 4) float64; xyz = unit tangent dP/du orthogonalised against the normal,
               w = +1 or -1 handedness (B = w * (N x T)). Vertices whose faces have no UV
               extent get an arbitrary unit tangent orthogonal to N and w = +1.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    t = np.asarray(uv, dtype=np.float64)
    n = np.asarray(normals, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or t.shape != (len(v), 2) or n.shape != v.shape:
        raise ValueError(
            f"need vertices (V, 3), uv (V, 2), normals (V, 3); got {v.shape}, {t.shape}, {n.shape}"
        )
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must be (F, 3), got {f.shape}")

    # 1. Per face: dP/du and dP/dv from the 2x2 system [e1 e2] = [dP/du dP/dv] [duv1 duv2].
    p = v[f]
    q = t[f]
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    d1, d2 = q[:, 1] - q[:, 0], q[:, 2] - q[:, 0]
    det = d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]
    ok = np.abs(det) > 1e-20
    inv = np.divide(1.0, det, out=np.zeros_like(det), where=ok)[:, None]
    sdir = (e1 * d2[:, 1:2] - e2 * d1[:, 1:2]) * inv
    tdir = (e2 * d1[:, 0:1] - e1 * d2[:, 0:1]) * inv
    # Weight each face's directions by its 3D area (|e1 x e2| / 2): normalise them first so a
    # tiny UV triangle does not dominate through a huge dP/du.
    area = 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1, keepdims=True)
    sdir = _unit(sdir) * area
    tdir = _unit(tdir) * area

    # 2. Accumulate to vertices.
    acc_s = np.zeros_like(v)
    acc_t = np.zeros_like(v)
    np.add.at(acc_s, f.reshape(-1), np.repeat(sdir, 3, axis=0))
    np.add.at(acc_t, f.reshape(-1), np.repeat(tdir, 3, axis=0))

    # 3. Gram-Schmidt against the normal; fall back to any orthogonal direction.
    tan = acc_s - n * np.sum(acc_s * n, axis=1, keepdims=True)
    length = np.linalg.norm(tan, axis=1)
    bad = length < 1e-12
    if np.any(bad):
        tan[bad] = _any_orthogonal(n[bad])
        length[bad] = np.linalg.norm(tan[bad], axis=1)
    tan /= np.maximum(length, 1e-300)[:, None]
    w = np.where(np.sum(np.cross(n, tan) * acc_t, axis=1) < 0.0, -1.0, 1.0)
    return np.concatenate([tan, w[:, None]], axis=1)


def apply_normal_map(
    normals: np.ndarray, tangents: np.ndarray, tangent_space: np.ndarray
) -> np.ndarray:
    """Perturb shading normals by tangent-space normal-map values.

    normals       : (n, 3) float shading normals N (need not be unit), any frame
    tangents      : (n, 4) float, xyz tangent T in the same frame (need not be unit or exactly
                    orthogonal to N; it is re-orthogonalised), w the handedness sign
    tangent_space : (n, 3) float normal-map values in [-1, 1] (+Z out of the surface); a flat
                    map is (0, 0, 1)
    returns       : (n, 3) float32 unit normals normalize(x T + y B + z N), B = sign(w) N x T
    """
    nrm = np.asarray(normals, dtype=np.float32)
    tan = np.asarray(tangents, dtype=np.float32)
    ts = np.asarray(tangent_space, dtype=np.float32)
    if nrm.ndim != 2 or nrm.shape[1] != 3 or tan.shape != (len(nrm), 4) or ts.shape != nrm.shape:
        raise ValueError(
            f"need normals (n, 3), tangents (n, 4), tangent_space (n, 3); got {nrm.shape}, "
            f"{tan.shape}, {ts.shape}"
        )
    nrm = _unit(nrm)
    t = tan[:, :3] - nrm * np.sum(tan[:, :3] * nrm, axis=1, keepdims=True)
    t = _unit(t)
    b = np.cross(nrm, t) * np.where(tan[:, 3:4] < 0.0, -1.0, 1.0).astype(np.float32)
    out = ts[:, 0:1] * t + ts[:, 1:2] * b + ts[:, 2:3] * nrm
    return _unit(out)


def _unit(x: np.ndarray) -> np.ndarray:
    length = np.sqrt(np.sum(x * x, axis=-1, keepdims=True))
    return np.divide(x, length, out=np.zeros_like(x), where=length > 0)


def _any_orthogonal(n: np.ndarray) -> np.ndarray:
    """(m, 3) vectors orthogonal to the rows of n (not normalised)."""
    axis = np.where(np.abs(n[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    return np.cross(n, axis)
