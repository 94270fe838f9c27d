"""Small test scenes: a bumpy sphere with UVs in the unit cube, a smooth texture, and the partial
texture one view of it gives."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from stages.geometry.backproject import backproject, texel_surface
from stages.geometry.mesh import Mesh
from stages.geometry.raycast import RayCaster, render_gbuffer
from stages.geometry.sampling import (
    face_sampling_weights,
    sample_global_cameras,
    visible_pixel_counts,
)
from stages.geometry.shapes import bumpy_sphere
from stages.geometry.texture import render_material
from stages.geometry.uvraster import rasterize_uv
from tests.geometry.render_meshes import smooth_texture


class View(NamedTuple):
    """One view of a textured mesh, back-projected: what backproject.partial_textures holds."""

    texture: np.ndarray  # (T, T, 3) partial texture, zero where alpha is 0
    alpha: np.ndarray  # (T, T) {0, 1}
    face_weights: np.ndarray  # (F,)
    image: np.ndarray  # (R, R, 3) the view's albedo image


def bumpy_ball(resolution: int = 10, seed: int = 3) -> Mesh:
    """The procedural bumpy sphere (6 UV charts) scaled into the unit cube."""
    shape = bumpy_sphere(np.random.default_rng(seed), resolution, bumps=12, height=0.15)
    v = shape.vertices
    lo, hi = v.min(axis=0), v.max(axis=0)
    return Mesh((v - (lo + hi) / 2) / (hi - lo).max(), shape.faces, shape.uv)


def true_texture(size: int, seed: int = 0) -> np.ndarray:
    """A smooth tiling colour texture (the ground truth the oracle knows)."""
    return smooth_texture(size, seed)


def one_view(
    mesh: Mesh, caster: RayCaster, texture: np.ndarray, seed: int = 0, resolution: int = 192
) -> View:
    """Back-project the true texture seen by one global camera."""
    camera = sample_global_cameras(1, np.random.default_rng(seed), resolution=resolution)[0]
    g = render_gbuffer(mesh, camera, caster)
    image = render_material(g, texture).albedo
    raster = rasterize_uv(mesh, texture.shape[0])
    part = backproject(texel_surface(mesh, raster), camera, g, image)
    counts = visible_pixel_counts(g.face_id, len(mesh.faces), g.mask)
    weights = face_sampling_weights(mesh.face_areas, counts)
    return View(part.texture, part.alpha, weights, image)
