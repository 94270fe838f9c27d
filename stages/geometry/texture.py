"""Bilinear image and texture lookups, and the texture-mapped render R_mat.

Two lookups share one bilinear kernel:
- `sample_texture` at UVs, REPEAT wrapping (glTF's default sampler), texel centres at
  uv = ((c + 0.5) / W, 1 - (r + 0.5) / H) (v = 0 is the bottom row);
- `sample_image` at continuous pixel coordinates (x right, y down, centres at c + 0.5), clamped
  to the edge.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, NamedTuple

import cv2
import numpy as np

if TYPE_CHECKING:  # raycast imports this module for normal-map lookups
    from stages.geometry.raycast import GBuffer


# Points per row of the coordinate maps handed to cv2.remap.
_MAP_WIDTH = 4096
# Coordinates beyond this many texels are reduced before cv2.remap (see _bilinear).
_FAR = float(1 << 20)


class MaterialImages(NamedTuple):
    """Output of `render_material` (R_mat) for one view; zero outside the view's mask.

    albedo   : (H, W, 3) float32 linear colour
    alpha    : (H, W) float32 in [0, 1], the texture-mapped known-mask T_alpha
    material : (H, W, C) float32 texture-mapped material channels, or None when none was given
    """

    albedo: np.ndarray
    alpha: np.ndarray
    material: np.ndarray | None


def sample_texture(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup with REPEAT wrapping.

    texture : (H, W, C) or (H, W) float texture, row 0 at the top
    uv      : (..., 2) float, OBJ convention (v = 0 bottom row), any range (wrapped)
    returns : (..., C) or (...) float32, matching the texture's channel layout
    """
    tex = _as_image(texture, "texture")
    coords = np.asarray(uv, dtype=np.float32)
    if coords.shape[-1:] != (2,):
        raise ValueError(f"uv must be (..., 2), got {coords.shape}")
    h, w = tex.shape[:2]
    x = coords[..., 0] * np.float32(w) - np.float32(0.5)
    y = (np.float32(1.0) - coords[..., 1]) * np.float32(h) - np.float32(0.5)
    return _bilinear(tex, x, y, wrap=True)


def sample_image(image: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """Bilinear lookup at continuous pixel coordinates, clamped to the image edge.

    image   : (H, W, C) or (H, W) float image, row 0 at the top
    pixels  : (..., 2) float (x, y), pixel centres at (c + 0.5, r + 0.5)
    returns : (..., C) or (...) float32, matching the image's channel layout
    """
    img = _as_image(image, "image")
    coords = np.asarray(pixels, dtype=np.float32)
    if coords.shape[-1:] != (2,):
        raise ValueError(f"pixels must be (..., 2), got {coords.shape}")
    return _bilinear(img, coords[..., 0] - 0.5, coords[..., 1] - 0.5, wrap=False)


def render_material(
    gbuffer: GBuffer,
    albedo: np.ndarray,
    alpha: np.ndarray | None = None,
    material: np.ndarray | None = None,
) -> MaterialImages:
    """R_mat: texture-map albedo, known-mask and material textures into a view.

    gbuffer  : the view's geometry buffer (`render_gbuffer`); with supersampling, each pixel
               averages the lookups of its covered subsamples (anti-aliased texture detail; use
               `gbuffer.coverage` for soft silhouettes)
    albedo   : (T, T', 3) float texture
    alpha    : (T, T') float in [0, 1] known-mask texture T_alpha, or None for "all known"
    material : (T, T', C) float material texture (e.g. metallic/roughness packed as RGB), or None
    Textures may have different resolutions. Outputs are zero outside `gbuffer.mask`.
    """
    return render_materials([gbuffer], albedo, alpha, material)[0]


def render_materials(
    gbuffers: Sequence[GBuffer],
    albedo: np.ndarray,
    alpha: np.ndarray | None = None,
    material: np.ndarray | None = None,
) -> list[MaterialImages]:
    """`render_material` of each of several geometry buffers (of one supersampling), bit for
    bit, with one lookup per texture for all of their pixels (many small patches at once)."""
    alb = _as_image(albedo, "albedo")
    if alb.ndim != 3 or alb.shape[2] != 3:
        raise ValueError(f"albedo must be (T, T, 3), got {alb.shape}")
    alpha_img = None if alpha is None else _as_image(alpha, "alpha")
    if alpha_img is not None and alpha_img.ndim != 2:
        raise ValueError(f"alpha must be (T, T), got {alpha_img.shape}: drop the channel axis")
    mat = None if material is None else _as_image(material, "material")
    if mat is not None and mat.ndim != 3:
        raise ValueError(f"material must be (T, T, C), got {mat.shape}")
    if not gbuffers:
        return []
    n_sub = gbuffers[0].uv_samples.shape[2]
    if any(g.uv_samples.shape[2] != n_sub for g in gbuffers):
        raise ValueError("geometry buffers rendered together must share one supersampling")

    inside = [np.flatnonzero(g.mask) for g in gbuffers]
    uv = np.concatenate([g.uv_samples.reshape(-1, n_sub, 2)[i]
                         for g, i in zip(gbuffers, inside, strict=True)])
    weight = np.concatenate([g.sample_mask.reshape(-1, n_sub)[i]
                             for g, i in zip(gbuffers, inside, strict=True)]).astype(np.float32)
    weight /= np.maximum(weight.sum(axis=1, keepdims=True), 1.0)
    cuts = np.cumsum([len(i) for i in inside])[:-1]

    def render(tex: np.ndarray) -> list[np.ndarray]:
        values = sample_texture(tex, uv)
        # average the covered subsamples (a no-op copy-free slice without supersampling)
        values = values[:, 0] if n_sub == 1 else np.einsum("ns,ns...->n...", weight, values)
        images = []
        for g, where, part in zip(gbuffers, inside, np.split(values, cuts), strict=True):
            out = np.zeros((g.mask.size, *tex.shape[2:]), dtype=np.float32)
            out[where] = part
            images.append(out.reshape(*g.mask.shape, *tex.shape[2:]))
        return images

    alphas = ([g.mask.astype(np.float32) for g in gbuffers] if alpha_img is None
              else render(alpha_img))
    mats = [None] * len(gbuffers) if mat is None else render(mat)
    return [MaterialImages(a, b, m) for a, b, m in zip(render(alb), alphas, mats, strict=True)]


def texels_read(gbuffers: Sequence[GBuffer], size: int) -> np.ndarray:
    """(size, size) bool: the texels of a (size, size) texture that `render_material` of these
    G-buffers may read (the 4 x 4 texels around each lookup of a covered pixel, a superset of
    the bilinear 2 x 2, wrapped as `sample_texture` wraps)."""
    read = np.zeros((size, size), dtype=bool)
    offsets = np.arange(-1, 3)
    for g in gbuffers:
        uv = g.uv_samples[g.mask].reshape(-1, 2)
        x = np.floor(uv[:, 0] * np.float32(size) - np.float32(0.5)).astype(np.int64)
        y = np.floor((np.float32(1.0) - uv[:, 1]) * np.float32(size)
                     - np.float32(0.5)).astype(np.int64)
        rows = (y[:, None, None] + offsets[:, None]) % size
        cols = (x[:, None, None] + offsets[None, :]) % size
        read[rows, cols] = True
    return read


def _as_image(image: np.ndarray, name: str) -> np.ndarray:
    img = np.asarray(image, dtype=np.float32)
    if img.ndim not in (2, 3) or img.shape[0] < 1 or img.shape[1] < 1:
        raise ValueError(f"{name} must be (H, W) or (H, W, C), got {img.shape}")
    return img


def _bilinear(image: np.ndarray, x: np.ndarray, y: np.ndarray, wrap: bool) -> np.ndarray:
    """Bilinear interpolation at continuous coordinates where integer (x, y) = (c, r) is the
    centre of the texel in column c, row r. `wrap` repeats the image, else edges are clamped.

    OpenCV's remap does the work (float-exact for float32 maps of up to 4 channels, ~20x numpy);
    points go in as rows of a map image (remap needs sides < 32767), channels in groups of 4.
    """
    h, w = image.shape[:2]
    xs = x.reshape(-1).astype(np.float32)
    ys = y.reshape(-1).astype(np.float32)
    # remap wraps or clamps any coordinate itself, but its integer conversion overflows for
    # huge ones: bring those near the image first (rare; np.mod would cost ~3x the lookup).
    if xs.size and max(np.abs(xs).max(), np.abs(ys).max()) > _FAR:
        far = (np.abs(xs) > _FAR) | (np.abs(ys) > _FAR)  # only these: a lookup's result
        if wrap:                                         # never depends on the others
            xs[far] = xs[far] - w * np.floor(xs[far] / w)
            ys[far] = ys[far] - h * np.floor(ys[far] / h)
        else:
            xs[far] = np.clip(xs[far], -1.0, w)
            ys[far] = np.clip(ys[far], -1.0, h)
    n = len(xs)
    rows = max(1, -(-n // _MAP_WIDTH))
    map_x = np.zeros(rows * _MAP_WIDTH, dtype=np.float32)
    map_y = np.zeros(rows * _MAP_WIDTH, dtype=np.float32)
    map_x[:n] = xs
    map_y[:n] = ys
    map_x = map_x.reshape(rows, _MAP_WIDTH)
    map_y = map_y.reshape(rows, _MAP_WIDTH)
    border = cv2.BORDER_WRAP if wrap else cv2.BORDER_REPLICATE
    planes = image.reshape(h, w, -1)
    groups = [
        cv2.remap(
            np.ascontiguousarray(planes[:, :, c : c + 4]),
            map_x,
            map_y,
            cv2.INTER_LINEAR,
            borderMode=border,
        ).reshape(rows * _MAP_WIDTH, -1)[:n]
        for c in range(0, planes.shape[2], 4)
    ]
    out = groups[0] if len(groups) == 1 else np.concatenate(groups, axis=1)
    return out.reshape(*x.shape, *image.shape[2:])
