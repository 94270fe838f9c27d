"""A preview of a prepared mesh: four shaded renders and its UV layout, as one image."""

from __future__ import annotations

import math

import numpy as np

from stages.figures import contact_sheet
from stages.geometry.prepare import PreparedMesh
from stages.geometry.raycast import RayCaster, render_gbuffer
from stages.geometry.sampling import sample_global_cameras
from stages.geometry.texture import render_material
from stages.geometry.uvraster import rasterize_uv


def mesh_preview(prepared: PreparedMesh, size: int = 256, texture: np.ndarray | None = None
                 ) -> np.ndarray:
    """(H, W, 3) uint8: renders from four sides (textured when a texture is given or the mesh
    has one, else camera-frame normals) and the UV layout coloured by face."""
    mesh = prepared.mesh
    texture = prepared.texture if texture is None else texture
    caster = RayCaster(mesh)
    cams = sample_global_cameras(4, np.random.default_rng(0), (math.radians(15),) * 2,
                                 resolution=size)
    tiles, labels = [], []
    for k, cam in enumerate(cams):
        g = render_gbuffer(mesh, cam, caster, supersample=3)
        if texture is not None:
            light = 0.35 + 0.65 * np.clip(g.normal_cam[..., 2:3], 0.0, 1.0)
            image = render_material(g, texture).albedo * light
        else:
            image = np.where(g.mask[..., None], (g.normal_cam + 1.0) / 2.0, 0.0)
            image = image.astype(np.float32) ** 2.2  # shown as-is after sRGB encoding
        tiles.append(image)
        labels.append(f"view {k}")
    raster = rasterize_uv(mesh, size)
    colours = np.random.default_rng(1).uniform(0.2, 1.0, (max(len(mesh.faces), 1), 3))
    layout = np.where(raster.mask[..., None], colours[np.maximum(raster.face_id, 0)], 0.0)
    tiles.append(layout.astype(np.float32))
    labels.append("UV layout")
    return contact_sheet(tiles, labels=labels, cols=5, tile=size)


def turntable(mesh, texture: np.ndarray, frames: int = 24, size: int = 256,
              elevation_deg: float = 20.0) -> list[np.ndarray]:
    """Lit renders of the textured mesh from `frames` azimuths around +Y, as uint8 sRGB frames:
    albedo x (ambient + a key light above the camera), over a dark background."""
    from stages.figures import to_display
    from stages.geometry.cameras import Camera

    caster = RayCaster(mesh)
    distance = 0.8660254 / math.sin(math.radians(20.0))
    e = math.radians(elevation_deg)
    out = []
    for k in range(frames):
        a = 2 * math.pi * k / frames
        direction = np.array([math.cos(e) * math.sin(a), math.sin(e), math.cos(e) * math.cos(a)])
        cam = Camera(tuple(distance * direction), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0),
                     math.radians(40.0), size, size)
        g = render_gbuffer(mesh, cam, caster, supersample=3)
        key = direction + np.array([0.0, 0.8, 0.0])
        key /= np.linalg.norm(key)
        light = 0.25 + 0.85 * np.clip(g.normal_world @ key, 0.0, 1.0)[..., None]
        image = render_material(g, texture).albedo * light
        cover = g.coverage[..., None]
        out.append(to_display((image * cover + 0.03 * (1 - cover)).astype(np.float32), "color"))
    return out
