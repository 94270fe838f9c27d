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

What does not depend on the camera (texel points and normals) is computed once per mesh and
texture size by `texel_surface`.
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

    texture : (T, T, C) float32 (or (T, T) for single-channel images), zero where alpha is 0
    alpha   : (T, T) float32 in {0, 1}: texel received a value
    weight  : (T, T) float32 >= 0 blending weight (cos ** power; sums after `fuse`), 0 where
              alpha is 0
    """

    texture: np.ndarray
    alpha: np.ndarray
    weight: np.ndarray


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


def backproject(
    texels: TexelSurface,
    camera: Camera,
    gbuffer: GBuffer,
    image: np.ndarray,
    max_angle: float = math.radians(75.0),
    power: float = 2.0,
    depth_tolerance: float = 2e-3,
    erode: int = 1,
    discontinuity: float = 8.0,
) -> PartialTexture:
    """R_mat^-1 for one view: the image's values at the texels the camera sees well.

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
    t = texels.size
    channels = img.shape[2:]
    texture = np.zeros((t * t, *channels), dtype=np.float32)
    alpha = np.zeros(t * t, dtype=np.float32)
    weight = np.zeros(t * t, dtype=np.float32)
    view = _View(camera, gbuffer, _trusted_pixels(gbuffer, camera.focal_px, erode, discontinuity))
    scale = np.array([img.shape[1] / w, img.shape[0] / h], dtype=np.float32)
    # Texels in chunks: small temporaries stay in cache and are reused (no page faults).
    for start in range(0, len(texels.index), _CHUNK_TEXELS):
        chunk = slice(start, start + _CHUNK_TEXELS)
        kept, cos, pixels = view.texels_seen(texels, chunk, math.cos(max_angle), depth_tolerance)
        texel = texels.index[chunk][kept]
        texture[texel] = sample_image(img, pixels * scale)
        alpha[texel] = 1.0
        weight[texel] = cos**power
    return PartialTexture(
        texture.reshape(t, t, *channels), alpha.reshape(t, t), weight.reshape(t, t)
    )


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
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Texels of `chunk` that this view sees well: their indices within the chunk, cos of
        their view angle and their (n, 2) pixel coordinates."""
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
        return kept[seen], cos[seen], np.stack([px[seen], py[seen]], axis=1)


def fuse(partials: Sequence[PartialTexture]) -> PartialTexture:
    """Weighted fusion: texture = sum(w_i t_i) / sum(w_i) where any view reached the texel,
    alpha = 1 there, weight = sum(w_i)."""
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
    return PartialTexture(texture, alpha, weight)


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
