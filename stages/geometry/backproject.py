"""Back-projection R_mat^-1: view images -> partial textures, texel-centric, and their fusion.

Each covered texel's surface point is projected into the camera. It receives the image value
there (bilinear) when
1. it faces the camera: the angle between its normal and the direction to the camera is at most
   `max_angle`;
2. it is visible: its depth matches the view's geometry buffer at that pixel within a tolerance
   of `depth_tolerance` plus one pixel's footprint along the surface slope;
3. the pixel is trusted: covered, not on a depth discontinuity, and at least `erode` pixels away
   from the silhouette and from discontinuities (colours there mix surfaces).
Its weight is cos(angle) ** `power`. `fuse` blends several partial textures by weight.

A view coarser than the texture (one pixel spreads over several texels) leaves holes of a pixel's
size wherever a single pixel is rejected (a dark speck or a clipped highlight the de-lighting
does not trust): the known texels are dotted. `backproject` measures the view's footprint (texels
per pixel) and `close_holes` fills the holes no wider than about one footprint, inside one UV
chart, from the view's own known texels around them. Views as fine as the texture (footprint
below 1.5) are left as they are.

What does not depend on the camera (texel points and normals) is computed once per mesh and
texture size by `texel_surface`; the UV charts once by `chart_labels`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import cv2
import numpy as np

from stages.geometry.cameras import Camera
from stages.geometry.mesh import Mesh
from stages.geometry.raycast import GBuffer
from stages.geometry.texture import sample_image
from stages.geometry.uvraster import UVRaster, interpolate_texels


class TexelSurface(NamedTuple):
    """Surface points of the covered texels of a (T, T) texture (camera-independent).

    size    : T
    index   : (n,) int64 flat texel index (row * T + col) of each covered texel
    points  : (3, n) float32 world positions, channel-major (one row per axis)
    normals : (3, n) float32 unit interpolated vertex normals, channel-major
    n_dot_p : (n,) float32 normal . point (for the view angle without a per-view subtraction)
    p_sq    : (n,) float32 |point|^2
    """

    size: int
    index: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    n_dot_p: np.ndarray
    p_sq: np.ndarray


class PartialTexture(NamedTuple):
    """A texture known only where views reached it.

    texture   : (T, T, C) float32 (or (T, T) for single-channel images), zero where alpha is 0
    alpha     : (T, T) float32 in {0, 1}: texel received a value
    weight    : (T, T) float32 >= 0 blending weight (cos ** power; sums after `fuse`), 0 where
                alpha is 0
    footprint : texels per view pixel, as a length (the side of the square of texels one pixel
                covers), measured by `backproject`; 1.0 for a view as fine as the texture or
                finer (each reached texel has its own pixel); `fuse` keeps the largest
    """

    texture: np.ndarray
    alpha: np.ndarray
    weight: np.ndarray
    footprint: float = 1.0


def texel_surface(mesh: Mesh, raster: UVRaster) -> TexelSurface:
    """Texel points and normals of `mesh` for the texels covered in `raster`."""
    if raster.faces is not mesh.faces and not np.array_equal(raster.faces, mesh.faces):
        raise ValueError(
            "raster was made from a different mesh: pass rasterize_uv(mesh, size) of this mesh"
        )
    index = np.flatnonzero(raster.mask)
    points = interpolate_texels(raster, mesh.vertices, index)
    normals = interpolate_texels(raster, mesh.vertex_normals, index)
    normals /= np.maximum(np.sqrt(np.sum(normals**2, axis=0)), 1e-30)
    n_dot_p = np.sum(points * normals, axis=0)
    t = raster.mask.shape[0]
    return TexelSurface(t, index, points, normals, n_dot_p, np.sum(points**2, axis=0))


class TexelValues(NamedTuple):
    """A view's values at the texels it reaches (`backproject_texels`), sparse.

    texel     : (n,) int64 flat texel index, in the order of `TexelSurface.index`
    values    : (n, C) or (n,) float32 the image's values there
    weight    : (n,) float32 cos ** power of the view angle
    footprint : as `PartialTexture.footprint`
    """

    texel: np.ndarray
    values: np.ndarray
    weight: np.ndarray
    footprint: float


def backproject(texels: TexelSurface, camera: Camera, gbuffer: GBuffer, image: np.ndarray,
                **options) -> PartialTexture:
    """`backproject_texels` (the same arguments) scattered into a (T, T) partial texture."""
    got = backproject_texels(texels, camera, gbuffer, image, **options)
    t = texels.size
    texture = np.zeros((t * t, *got.values.shape[1:]), dtype=np.float32)
    alpha = np.zeros(t * t, dtype=np.float32)
    weight = np.zeros(t * t, dtype=np.float32)
    texture[got.texel] = got.values
    alpha[got.texel] = 1.0
    weight[got.texel] = got.weight
    return PartialTexture(texture.reshape(t, t, *got.values.shape[1:]), alpha.reshape(t, t),
                          weight.reshape(t, t), got.footprint)


def backproject_texels(
    texels: TexelSurface,
    camera: Camera,
    gbuffer: GBuffer,
    image: np.ndarray,
    max_angle: float = math.radians(75.0),
    power: float = 2.0,
    depth_tolerance: float = 2e-3,
    erode: int = 1,
    discontinuity: float = 8.0,
) -> TexelValues:
    """R_mat^-1 for one view: the image's values at the texels the camera sees well, sparse
    (no (T, T) arrays: for the many small cameras of a completion plan; `backproject` makes
    the dense partial texture).

    texels          : `texel_surface(mesh, raster)` of the mesh the view was rendered from
    camera          : the view's camera
    gbuffer         : `render_gbuffer(mesh, camera, caster)` of that view (visibility)
    image           : (H', W', C) or (H', W') float values to back-project (albedo, materials,
                      scalars); any resolution with the camera's aspect ratio (e.g. an
                      upscaled albedo view)
    max_angle       : largest angle between texel normal and direction to the camera, radians
    power           : weight exponent p in cos ** p
    depth_tolerance : depth slack in world units (the unit cube) on top of one pixel's
                      footprint along the slope
    erode           : pixels trimmed from the silhouette and from depth discontinuities
    discontinuity   : depth jump between neighbouring pixels, in pixel footprints
                      (depth / focal length in pixels), that marks an occlusion edge
    The footprint of the result is sqrt(reached texels / camera pixels they project into), at
    least 1: the mean side, in texels, of one pixel's patch of texels.
    """
    h, w = camera.height, camera.width
    if gbuffer.depth.shape != (h, w):
        raise ValueError(
            f"gbuffer is {gbuffer.depth.shape} but the camera is ({h}, {w}): pass the gbuffer "
            "rendered from this camera"
        )
    img = np.asarray(image, dtype=np.float32)
    if img.ndim not in (2, 3) or img.shape[0] * w != img.shape[1] * h:
        raise ValueError(
            f"image must be (H', W'[, C]) with the camera's aspect {w}:{h}, got {img.shape}"
        )
    if not 0.0 < max_angle < math.pi / 2:
        raise ValueError(f"max_angle must be in (0, pi/2) radians, got {max_angle!r}")
    if isinstance(erode, bool) or int(erode) != erode or erode < 0:
        raise ValueError(f"erode must be a non-negative integer, got {erode!r}")
    view = _View(camera, gbuffer, _trusted_pixels(gbuffer, camera.focal_px, erode, discontinuity))
    scale = np.array([img.shape[1] / w, img.shape[0] / h], dtype=np.float32)
    hit = np.zeros(h * w, dtype=bool)  # camera pixels some reached texel projects into
    found, values, weights = [], [], []
    # Texels in chunks: small temporaries stay in cache and are reused (no page faults).
    for start in range(0, len(texels.index), _CHUNK_TEXELS):
        chunk = slice(start, start + _CHUNK_TEXELS)
        kept, cos, pixels, pixel = view.texels_seen(
            texels, chunk, math.cos(max_angle), depth_tolerance
        )
        found.append(texels.index[chunk][kept])
        values.append(sample_image(img, pixels * scale))
        weights.append(cos**power)
        hit[pixel] = True
    if not found:  # a surface with no texels
        return TexelValues(np.zeros(0, dtype=np.int64), np.zeros((0, *img.shape[2:]),
                           dtype=np.float32), np.zeros(0, dtype=np.float32), 1.0)
    texel = np.concatenate(found)
    return TexelValues(texel, np.concatenate(values).astype(np.float32, copy=False),
                       np.concatenate(weights).astype(np.float32, copy=False),
                       math.sqrt(max(len(texel) / max(int(hit.sum()), 1), 1.0)))


def chart_labels(texels: TexelSurface) -> np.ndarray:
    """(T, T) int32 UV chart of each texel: 4-connected regions of covered texels numbered from
    1, 0 for texels no face covers. Charts a gutter of one texel separates are told apart; charts
    whose texels touch side by side count as one."""
    t = texels.size
    covered = np.zeros(t * t, dtype=np.uint8)
    covered[texels.index] = 1
    _, labels = cv2.connectedComponents(covered.reshape(t, t), connectivity=4, ltype=cv2.CV_32S)
    return labels


def close_holes(
    partial: PartialTexture,
    texels: TexelSurface,
    charts: np.ndarray | None = None,
    samples: PartialTexture | None = None,
    min_known: float = 0.5,
) -> PartialTexture:
    """Fill the holes of one view's partial texture that are no wider than about one view pixel.

    partial   : one view's `backproject` result (alpha may be trimmed further, e.g. by
                confidence); its `footprint` f sets the scale, r = f rounded texels
    texels    : `texel_surface` of the mesh and texture size of `partial`
    charts    : `chart_labels(texels)`, computed when None
    samples   : optional values of this same view at texels `partial` leaves unknown although
                the view reached them (e.g. trimmed for low de-lighting confidence): a closed
                texel with samples.alpha > 0 keeps its own sample and weight instead of the
                neighbours' mean
    min_known : least share of known texels among a hole texel's same-chart texels within r
    A hole is a 4-connected set of covered, unknown texels. It is closed when every one of its
    texels has at least `min_known` of the texels of its own chart within r (Chebyshev
    distance) known: that bounds its width to about 1.4 f texels (a footprint-sized hole passes
    at its centre), while the unknown region beyond a silhouette, an occlusion or the view's
    edge never passes (it reaches texels far from any known one). A closed texel's values and
    weight are the Gaussian-weighted mean (sigma f / 2) of the known texels of its chart within r
    (or its own, see `samples`): nothing crosses a UV seam, no unmapped texel is filled, and no
    texel farther than r from a known texel of this view becomes known. Views with
    f < `MIN_FOOTPRINT` (1.5) are returned as they are: their holes of a pixel's size are a
    texel or two, and views as fine as the texture (f = 1, or up to about 1.2 where a few
    grazing pixels take two texels) keep exactly their texels.
    """
    t = texels.size
    tex = np.asarray(partial.texture, dtype=np.float32)
    alpha = np.asarray(partial.alpha)
    if alpha.shape != (t, t) or tex.shape[:2] != (t, t):
        raise ValueError(
            f"partial texture is {tex.shape} with alpha {alpha.shape} but the texels "
            f"are of a ({t}, {t}) texture: pass texel_surface of the same texture size"
        )
    if samples is not None and (
        np.shape(samples.alpha) != (t, t) or np.shape(samples.texture) != tex.shape
    ):
        raise ValueError(
            f"samples must have the partial texture's shapes {tex.shape} and "
            f"{(t, t)}, got {samples.texture.shape} and {samples.alpha.shape}"
        )
    labels = chart_labels(texels) if charts is None else np.asarray(charts)
    if labels.shape != (t, t):
        raise ValueError(f"charts must be ({t}, {t}) like the texture, got {labels.shape}")
    if not 0.0 < min_known <= 1.0:
        raise ValueError(f"min_known must be in (0, 1], got {min_known!r}")
    f = float(partial.footprint)
    known = alpha > 0
    unknown = (labels > 0) & ~known
    if not f >= MIN_FOOTPRINT or not known.any() or not unknown.any():
        return partial
    r = int(f + 0.5)
    # 1. Holes: components of unknown texels all within r of a known one.
    near = cv2.dilate(known.astype(np.uint8), np.ones((2 * r + 1, 2 * r + 1), np.uint8)) > 0
    n_holes, holes = cv2.connectedComponents(
        unknown.astype(np.uint8), connectivity=4, ltype=cv2.CV_32S
    )
    hole = holes.reshape(-1)
    far = np.bincount(hole[np.flatnonzero(unknown & ~near)], minlength=n_holes)
    candidate = np.flatnonzero(unknown.reshape(-1) & (far[hole] == 0))
    if len(candidate) == 0:
        return partial
    # 2. Known share and Gaussian-weighted sums over each candidate's window, own chart only.
    chart, known_flat = labels.reshape(-1), known.reshape(-1)
    values = tex.reshape(t * t, -1)
    weights = np.asarray(partial.weight, dtype=np.float32).reshape(-1)
    rows, cols = np.divmod(candidate, t)
    home = chart[candidate]
    same_n = np.zeros(len(candidate), dtype=np.int32)
    known_n = np.zeros(len(candidate), dtype=np.int32)
    g_sum = np.zeros(len(candidate), dtype=np.float32)
    v_sum = np.zeros((len(candidate), values.shape[1]), dtype=np.float32)
    w_sum = np.zeros(len(candidate), dtype=np.float32)
    two_sigma_sq = 2.0 * (f / 2.0) ** 2
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            rr, cc = rows + dy, cols + dx
            inside = (rr >= 0) & (rr < t) & (cc >= 0) & (cc < t)
            nb = np.where(inside, rr * t + cc, 0)
            same = inside & (chart[nb] == home)
            k = same & known_flat[nb]
            same_n += same
            known_n += k
            g = np.float32(math.exp(-(dy * dy + dx * dx) / two_sigma_sq)) * k
            g_sum += g
            v_sum += g[:, None] * values[nb]
            w_sum += g * weights[nb]
    # 3. Close the holes whose every texel passes.
    fails = known_n < min_known * same_n
    failed = np.bincount(hole[candidate[fails]], minlength=n_holes)
    close = ~fails & (failed[hole[candidate]] == 0)
    fill = candidate[close]
    texture = tex.copy()
    texture.reshape(t * t, -1)[fill] = v_sum[close] / g_sum[close, None]
    out_alpha = alpha.astype(np.float32, copy=True)
    out_alpha.reshape(-1)[fill] = 1.0
    out_weight = weights.copy()
    out_weight[fill] = w_sum[close] / g_sum[close]
    if samples is not None:
        own = fill[np.asarray(samples.alpha).reshape(-1)[fill] > 0]
        texture.reshape(t * t, -1)[own] = np.asarray(samples.texture).reshape(t * t, -1)[own]
        out_weight[own] = np.asarray(samples.weight).reshape(-1)[own]
    return PartialTexture(texture, out_alpha, out_weight.reshape(t, t), f)


# Least footprint (texels per view pixel) at which `close_holes` closes anything.
MIN_FOOTPRINT = 1.5

# Texels per chunk in `backproject`.
_CHUNK_TEXELS = 1 << 16


class _View:
    """What one view needs to test texels: camera terms, depth buffer and trusted pixels."""

    def __init__(self, camera: Camera, gbuffer: GBuffer, trusted: np.ndarray) -> None:
        self.h, self.w = camera.height, camera.width
        self.focal = np.float32(camera.focal_px)
        self.centre = np.asarray(camera.position, dtype=np.float32)
        self.centre_sq = np.float32(self.centre @ self.centre)
        self.rotation = camera.rotation.astype(np.float32)
        self.depth = gbuffer.depth.reshape(-1)
        self.trusted = trusted.reshape(-1)

    def texels_seen(
        self, texels: TexelSurface, chunk: slice, min_cos: float, depth_tolerance: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Texels of `chunk` that this view sees well: their indices within the chunk, cos of
        their view angle, their (n, 2) pixel coordinates and (n,) flat pixel indices."""
        points = texels.points[:, chunk]
        # 1. Facing: cos = n . (c - p) / |c - p|, from camera-independent n . p and |p|^2.
        c_dot_p = self.centre @ points
        dist = np.sqrt(np.maximum(self.centre_sq - 2.0 * c_dot_p + texels.p_sq[chunk], 1e-30))
        cos = (self.centre @ texels.normals[:, chunk] - texels.n_dot_p[chunk]) / dist
        kept = np.flatnonzero(cos >= min_cos)
        cos = cos[kept]
        # 2. Projection (camera frame: x right, y up, looking down -Z).
        pc = self.rotation @ (points[:, kept] - self.centre[:, None])
        depth = -pc[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            px = self.w / 2 + self.focal * pc[0] / depth
            py = self.h / 2 - self.focal * pc[1] / depth
        inside = np.flatnonzero((depth > 0) & (px >= 0) & (px < self.w) & (py >= 0) & (py < self.h))
        kept, cos, depth, px, py = kept[inside], cos[inside], depth[inside], px[inside], py[inside]
        # 3. Visible: depth matches the buffer at the nearest pixel within the tolerance plus
        #    one pixel footprint along the slope; and the pixel is trusted.
        pixel = py.astype(np.int64) * self.w + px.astype(np.int64)
        slope = np.sqrt(np.maximum(1.0 - cos**2, 0.0)) / cos
        tolerance = depth_tolerance + depth / self.focal * slope
        seen = self.trusted[pixel] & (np.abs(depth - self.depth[pixel]) <= tolerance)
        return kept[seen], cos[seen], np.stack([px[seen], py[seen]], axis=1), pixel[seen]


def fuse(partials: Sequence[PartialTexture]) -> PartialTexture:
    """Weighted fusion: texture = sum(w_i t_i) / sum(w_i) where any view reached the texel,
    alpha = 1 there, weight = sum(w_i), footprint the largest of the views'."""
    if len(partials) == 0:
        raise ValueError("fuse needs at least one partial texture, got none")
    shape = partials[0].texture.shape
    if any(p.texture.shape != shape for p in partials):
        shapes = sorted({p.texture.shape for p in partials})
        raise ValueError(f"partial textures must share one shape, got {shapes}")
    total = np.zeros(shape, dtype=np.float32)
    weight = np.zeros(shape[:2], dtype=np.float32)
    for p in partials:
        wp = p.weight * (p.alpha > 0)
        total += p.texture * (wp if len(shape) == 2 else wp[..., None])
        weight += wp
    alpha = (weight > 0).astype(np.float32)
    safe = np.where(weight > 0, weight, 1.0)
    texture = total / (safe if len(shape) == 2 else safe[..., None])
    return PartialTexture(texture, alpha, weight, max(float(p.footprint) for p in partials))


def _trusted_pixels(gbuffer: GBuffer, focal_px: float, erode: int, jump: float) -> np.ndarray:
    """(H, W) bool: covered pixels not beside a depth jump of more than `jump` pixel footprints
    (depth / focal_px), then eroded by `erode` pixels (which trims the silhouette too)."""
    depth = np.where(gbuffer.mask, gbuffer.depth, 0.0).astype(np.float32)
    good = gbuffer.mask.copy()
    for a, b, good_a, good_b in (
        (depth[:-1], depth[1:], good[:-1], good[1:]),  # vertical neighbours
        (depth[:, :-1], depth[:, 1:], good[:, :-1], good[:, 1:]),  # horizontal neighbours
    ):
        edge = np.abs(a - b) > jump * np.minimum(a, b) / focal_px
        edge &= (a > 0) & (b > 0)  # background pairs are the silhouette, left to erosion
        good_a &= ~edge
        good_b &= ~edge
    if erode > 0:
        kernel = np.ones((3, 3), dtype=np.uint8)
        good = cv2.erode(good.astype(np.uint8), kernel, iterations=erode).astype(bool)
    return good
