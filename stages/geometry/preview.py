"""A preview of a prepared mesh: four renders and its UV layout, as one image (textured renders
lit by pyrender, `stages.geometry.lit`; untextured ones show camera-frame normals, ray cast)."""

from __future__ import annotations

import math

import numpy as np

from stages.figures import contact_sheet
from stages.geometry.lit import lit_renders
from stages.geometry.prepare import PreparedMesh
from stages.geometry.raycast import RayCaster, render_gbuffer
from stages.geometry.sampling import sample_global_cameras
from stages.geometry.uvraster import rasterize_uv


def mesh_preview(prepared: PreparedMesh, size: int = 256, texture: np.ndarray | None = None,
                 material: np.ndarray | None = None) -> np.ndarray:
    """(H, W, 3) uint8: renders from four sides (lit, with `material`'s packed metallic and
    roughness when given, when a texture is given or the mesh has one, else camera-frame
    normals) and the UV layout coloured by face."""
    mesh = prepared.mesh
    texture = prepared.texture if texture is None else texture
    cams = sample_global_cameras(4, np.random.default_rng(0), (math.radians(15),) * 2,
                                 resolution=size)
    if texture is not None:
        tiles = lit_renders(mesh, cams, texture, material)
    else:
        caster = RayCaster(mesh)
        tiles = []
        for cam in cams:
            g = render_gbuffer(mesh, cam, caster, supersample=3)
            image = np.where(g.mask[..., None], (g.normal_cam + 1.0) / 2.0, 0.0)
            tiles.append(image.astype(np.float32) ** 2.2)  # shown as-is after sRGB encoding
    labels = [f"view {k}" for k in range(len(cams))]
    raster = rasterize_uv(mesh, size)
    colours = np.random.default_rng(1).uniform(0.2, 1.0, (max(len(mesh.faces), 1), 3))
    layout = np.where(raster.mask[..., None], colours[np.maximum(raster.face_id, 0)], 0.0)
    tiles.append(layout.astype(np.float32))
    labels.append("UV layout")
    return contact_sheet(tiles, labels=labels, cols=5, tile=size)
