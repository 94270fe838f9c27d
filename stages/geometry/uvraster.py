"""UV-space rasterisation: which face and barycentrics each texel of a square texture belongs to.

A texel belongs to a face when its centre, uv = ((c + 0.5) / T, 1 - (r + 0.5) / T), lies in the
face's UV triangle (edges included). Policies, matching the working-mesh UV policy:
- UVs outside [0, 1] wrap (REPEAT, glTF's default sampler): a face at u = -0.05 covers texels at
  the right edge;
- overlapping UV faces (folds, stacked charts): the lowest face index wins;
- mirrored faces (negative UV area) rasterise like the others; zero-area UV faces get no texels.
Faces are scan-converted, vectorised over all faces: per face and texel row the span of
columns whose centres are inside, then the texels of the spans in chunks.
"""

from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np

from stages.geometry.mesh import Mesh

# Texels written per chunk (bounds temporaries; small chunks also stay in cache).
_CHUNK_TEXELS = 1 << 16
# Texel centres this far outside a triangle (in barycentric units) still count as inside, so a
# centre exactly on a shared edge is never lost to rounding.
_EDGE_EPS = 1e-6


class UVRaster(NamedTuple):
    """Texel -> surface map of a (T, T) texture.

    face_id : (T, T) int32 face owning the texel centre, -1 for empty texels
    bary    : (T, T, 3) float32 barycentrics of the texel centre in that face (0 when empty)
    mask    : (T, T) bool, texel is covered by some face
    faces   : (F, 3) int64 the faces the ids refer to (the mesh's, not a copy)
    """

    face_id: np.ndarray
    bary: np.ndarray
    mask: np.ndarray
    faces: np.ndarray


class DilatedTexture(NamedTuple):
    """Output of `dilate`.

    texture : (T, T, C) float32, known texels unchanged, padded texels filled
    alpha   : (T, T) float32 in {0, 1}, 1 for known and filled texels
    """

    texture: np.ndarray
    alpha: np.ndarray


def rasterize_uv(mesh: Mesh, size: int) -> UVRaster:
    """Rasterise the mesh's UV layout into a (size, size) texel grid.

    mesh : working mesh; uv (V, 2) in the OBJ convention, any range (wrapped)
    size : texture width = height T in texels
    """
    if isinstance(size, bool) or int(size) != size or size < 1:
        raise ValueError(f"size must be a positive integer texel count, got {size!r}")
    t = int(size)
    n_faces = len(mesh.faces)
    # Texel coordinates where texel (r, c) has its centre at integer (x, y) = (c, r).
    corners = mesh.uv[mesh.faces]  # (F, 3, 2)
    x = corners[..., 0] * t - 0.5
    y = (1.0 - corners[..., 1]) * t - 0.5

    # 1. Per face: barycentrics as affine functions b_i = a_i x + b_i y + c_i of texel coords.
    e1x, e1y = x[:, 1] - x[:, 0], y[:, 1] - y[:, 0]
    e2x, e2y = x[:, 2] - x[:, 0], y[:, 2] - y[:, 0]
    det = e1x * e2y - e2x * e1y
    ok = np.abs(det) > 1e-12  # zero-area UV faces get no texels
    inv = np.divide(1.0, det, out=np.zeros_like(det), where=ok)
    ax = np.stack([np.zeros_like(inv), e2y * inv, -e1y * inv], axis=1)
    by = np.stack([np.zeros_like(inv), -e2x * inv, e1x * inv], axis=1)
    c = np.stack(
        [
            np.zeros_like(inv),
            (y[:, 0] * e2x - x[:, 0] * e2y) * inv,
            (x[:, 0] * e1y - y[:, 0] * e1x) * inv,
        ],
        axis=1,
    )
    ax[:, 0], by[:, 0], c[:, 0] = -ax[:, 1] - ax[:, 2], -by[:, 1] - by[:, 2], 1 - c[:, 1] - c[:, 2]

    # 2. Scanline spans: per (face, texel row) the columns whose centres are inside.
    r_lo = np.ceil(y.min(axis=1)).astype(np.int64)
    heights = np.where(ok, np.floor(y.max(axis=1)).astype(np.int64) - r_lo + 1, 0).clip(0)
    span_face = np.repeat(np.arange(n_faces), heights)
    span_row = r_lo[span_face] + _ramp(heights)
    k = by[span_face] * span_row[:, None] + c[span_face]  # b_i = a_i x + k_i on this row
    a = ax[span_face]
    with np.errstate(divide="ignore", invalid="ignore"):
        bound = (-_EDGE_EPS - k) / a  # where b_i = -eps
    lo = np.max(np.where(a > 0, bound, -np.inf), axis=1)
    hi = np.min(np.where(a < 0, bound, np.inf), axis=1)
    lo = np.maximum(lo, x[span_face].min(axis=1) - 1e-9)  # bounded by the face's box
    hi = np.minimum(hi, x[span_face].max(axis=1) + 1e-9)
    empty_row = np.any((a == 0) & (k < -_EDGE_EPS), axis=1)
    col_lo = np.ceil(lo).astype(np.int64)
    widths = np.where(empty_row, 0, np.floor(hi).astype(np.int64) - col_lo + 1).clip(0)

    # 3. Texels of the spans in chunks; the lowest face index wins. Spans ascend by face, so
    #    a texel keeps its first owner; bary is written only where this chunk's face won.
    best = np.full(t * t, n_faces, dtype=np.int64)  # n_faces = "no face yet"
    bary = np.zeros((t * t, 3), dtype=np.float32)
    ends = np.cumsum(widths)
    first = 0
    while first < len(widths):
        start = ends[first] - widths[first]
        last = max(first + 1, int(np.searchsorted(ends, start + _CHUNK_TEXELS, side="right")))
        spans = np.arange(first, last)
        first = last
        per = widths[spans]
        spans = np.repeat(spans, per)
        if len(spans) == 0:
            continue
        col = col_lo[spans] + _ramp(per)
        b1 = a[spans, 1] * col + k[spans, 1]
        b2 = a[spans, 2] * col + k[spans, 2]
        face = span_face[spans]
        texel = (span_row[spans] % t) * t + col % t
        np.minimum.at(best, texel, face)
        won = best[texel] == face
        bary[texel[won]] = np.stack([1.0 - b1[won] - b2[won], b1[won], b2[won]], axis=1)

    mask = best < n_faces
    face_id = np.where(mask, best, -1).astype(np.int32)
    return UVRaster(face_id.reshape(t, t), bary.reshape(t, t, 3), mask.reshape(t, t), mesh.faces)


def _ramp(counts: np.ndarray) -> np.ndarray:
    """0, 1, ..., counts[0] - 1, 0, 1, ..., counts[1] - 1, ... as int64."""
    total = int(counts.sum())
    return np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)


def interpolate(raster: UVRaster, per_vertex_values: np.ndarray) -> np.ndarray:
    """Barycentric interpolation of per-vertex values at texel centres.

    raster            : `rasterize_uv` output
    per_vertex_values : (V, C) float values (e.g. mesh.vertices for texel positions,
                        mesh.vertex_normals for normals, renormalise those yourself)
    returns           : (T, T, C) float32, zero at empty texels
    """
    t = raster.mask.shape[0]
    index = np.flatnonzero(raster.mask)
    values = interpolate_texels(raster, per_vertex_values, index)
    out = np.zeros((t * t, len(values)), dtype=np.float32)
    out[index] = values.T
    return out.reshape(t, t, len(values))


def interpolate_texels(
    raster: UVRaster, per_vertex_values: np.ndarray, index: np.ndarray
) -> np.ndarray:
    """`interpolate` at chosen covered texels only, channel-major.

    raster            : `rasterize_uv` output
    per_vertex_values : (V, C) float values
    index             : (n,) int flat texel indices (row * T + col), all covered
    returns           : (C, n) float32
    """
    values = np.asarray(per_vertex_values, dtype=np.float32)
    if values.ndim != 2:
        raise ValueError(f"per_vertex_values must be (V, C), got {values.shape}")
    if len(raster.faces) and raster.faces.max() >= len(values):
        raise ValueError(
            f"per_vertex_values has {len(values)} rows but the raster's faces index vertex "
            f"{raster.faces.max()}: pass one row per mesh vertex"
        )
    c = values.shape[1]
    table = values[raster.faces].reshape(len(raster.faces), 3 * c)  # [v0 | v1 | v2] per face
    face_id = raster.face_id.reshape(-1)
    bary = raster.bary.reshape(-1, 3)
    out = np.empty((c, len(index)), dtype=np.float32)
    # chunks of texels; rows gathered whole, then weighted channel-major (see raycast)
    for start in range(0, len(index), _CHUNK_TEXELS):
        chunk = index[start : start + _CHUNK_TEXELS]
        rows = cv2.transpose(np.take(table, face_id[chunk], axis=0))  # (3C, n)
        b = cv2.transpose(np.ascontiguousarray(bary[chunk]))  # (3, n)
        out[:, start : start + len(chunk)] = (
            rows[:c] * b[0] + rows[c : 2 * c] * b[1] + rows[2 * c :] * b[2]
        )
    return out


def dilate(texture: np.ndarray, alpha: np.ndarray, pixels: int) -> DilatedTexture:
    """Seam padding: grow known texels into empty ones, `pixels` rings deep.

    Each ring fills every empty texel that has known 8-neighbours with their mean; neighbours
    wrap around the texture edges (REPEAT). Deterministic; known texels keep their values.

    texture : (T, T, C) or (T, T) float texture
    alpha   : (T, T) float or bool, texels with alpha > 0 are known
    pixels  : number of rings (>= 0)
    """
    tex = np.asarray(texture, dtype=np.float32)
    squeeze = tex.ndim == 2
    if squeeze:
        tex = tex[..., None]
    a = np.asarray(alpha)
    if tex.ndim != 3 or a.shape != tex.shape[:2]:
        raise ValueError(
            f"texture must be (T, T, C) or (T, T) and alpha (T, T), got {np.shape(texture)} "
            f"and {a.shape}"
        )
    if isinstance(pixels, bool) or int(pixels) != pixels or pixels < 0:
        raise ValueError(f"pixels must be a non-negative integer, got {pixels!r}")
    known = (a > 0).astype(np.float32)
    out = tex * known[..., None]
    kernel = np.ones((3, 3), dtype=np.float32)
    for _ in range(int(pixels)):
        total = _wrap_filter(out, kernel)
        count = _wrap_filter(known, kernel)
        grow = (known == 0) & (count > 0)
        if not grow.any():
            break
        out[grow] = total[grow] / count[grow][:, None]
        known[grow] = 1.0
    texture_out = out[..., 0] if squeeze else out
    return DilatedTexture(texture_out, known)


def _wrap_filter(image: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    """Correlate with `kernel`, wrapping around the edges; keeps (H, W, C) even for C = 1."""
    pad = kernel.shape[0] // 2
    padded = cv2.copyMakeBorder(image, pad, pad, pad, pad, cv2.BORDER_WRAP)
    out = cv2.filter2D(padded, -1, kernel, borderType=cv2.BORDER_CONSTANT)
    out = out[pad:-pad, pad:-pad]
    return out.reshape(image.shape)


def pad_gutters(texture: np.ndarray, alpha: np.ndarray, mapped: np.ndarray, pixels: int = 2
                ) -> DilatedTexture:
    """Grow a partial texture into the unmapped texels around UV islands only, so bilinear
    lookups at island borders (UV seams) read known values; mapped texels that are unknown stay
    unknown.

    texture : (T, T, C) float partial texture
    alpha   : (T, T) float or bool known-mask
    mapped  : (T, T) bool, texels some face covers (`UVRaster.mask`)
    returns DilatedTexture (texture, alpha) with alpha 1 on the padded gutter texels
    """
    known = np.asarray(alpha) > 0
    grown = dilate(texture, known.astype(np.float32), pixels)
    gutter = (grown.alpha > 0) & ~np.asarray(mapped, dtype=bool)
    out = np.where(gutter[..., None] if np.ndim(texture) == 3 else gutter, grown.texture, texture)
    return DilatedTexture(out.astype(np.float32), (known | gutter).astype(np.float32))
