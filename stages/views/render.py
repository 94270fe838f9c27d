"""The procedural view generator's two steps over a mesh: bake an appearance into a full
texture, and render a lit view of it (no file I/O)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from stages.geometry.cameras import Camera
from stages.geometry.mesh import Mesh
from stages.geometry.raycast import RayCaster, render_gbuffer
from stages.geometry.texture import render_material
from stages.geometry.uvraster import UVRaster, dilate, interpolate
from stages.views.procedural import Appearance, Lighting, albedo_at, shade


class LitView(NamedTuple):
    """image  : (H, W, 3) float32 linear lit render over the background
    albedo : (H, W, 3) float32 linear albedo render, 0 off the mesh
    mask   : (H, W) bool coverage
    """

    image: np.ndarray
    albedo: np.ndarray
    mask: np.ndarray


def bake_appearance(mesh: Mesh, raster: UVRaster, features: np.ndarray, appearance: Appearance,
                    pad: int = 4) -> np.ndarray:
    """The appearance's albedo at every mapped texel: the view's ground-truth texture.

    raster   : `rasterize_uv(mesh, T)`
    features : (V, 5) per-vertex features (`SurfaceFeatures.as_matrix()`)
    pad      : texels of seam padding around UV islands (bilinear lookups read across them)
    returns (T, T, 3) float32 linear albedo (padding included, zero beyond it)
    """
    index = raster.mask.reshape(-1)
    points = interpolate(raster, mesh.vertices).reshape(-1, 3)[index]
    normals = interpolate(raster, mesh.vertex_normals).reshape(-1, 3)[index]
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    feats = interpolate(raster, features).reshape(-1, features.shape[1])[index]
    t = raster.mask.shape[0]
    texture = np.zeros((t * t, 3), dtype=np.float32)
    texture[index] = albedo_at(appearance, points, normals, feats)
    texture = texture.reshape(t, t, 3)
    return dilate(texture, raster.mask.astype(np.float32), pad).texture


def render_lit_view(mesh: Mesh, caster: RayCaster, camera: Camera, texture: np.ndarray,
                    lighting: Lighting, background: np.ndarray, supersample: int = 3) -> LitView:
    """Render `texture` on the mesh from `camera` under `lighting` (R_mat, then shading)."""
    g = render_gbuffer(mesh, camera, caster, supersample=supersample)
    albedo = render_material(g, texture).albedo
    view_dirs = np.asarray(camera.position, dtype=np.float64) - g.position
    view_dirs /= np.maximum(np.linalg.norm(view_dirs, axis=-1, keepdims=True), 1e-12)
    lit = shade(albedo, g.normal_world, view_dirs, g.mask, lighting, background)
    coverage = g.coverage[..., None]
    image = lit * coverage + np.asarray(background, np.float32) * (1.0 - coverage)
    return LitView(image.astype(np.float32), albedo, g.mask)
