"""Preview sheets of a completion or a fill: textures before and after, where the texels came
from, and lit renders of the mesh (pyrender, `stages.geometry.lit`; pure: uint8 images for
`stages.figures.save_png`)."""

from __future__ import annotations

import numpy as np

from stages.apps.complete import DILATION, EMPTY, HOLE_FILL, KNOWN, MODEL
from stages.figures import contact_sheet
from stages.geometry.cameras import Camera
from stages.geometry.lit import lit_renders
from stages.geometry.mesh import Mesh
from stages.geometry.raycast import RayCaster, render_gbuffer
from stages.geometry.sampling import sample_global_cameras
from stages.geometry.uvraster import UVRaster

# Display colours (sRGB uint8) of texel sources.
SOURCE_COLOURS = {
    EMPTY: (0, 0, 0),
    KNOWN: (128, 128, 128),
    MODEL: (60, 200, 90),
    DILATION: (240, 210, 40),
    HOLE_FILL: (230, 60, 50),
}


def source_image(source: np.ndarray) -> np.ndarray:
    """(T, T) uint8 texel sources -> (T, T, 3) uint8 colours (grey known, green model, yellow
    dilation, red hole fill, black empty)."""
    out = np.zeros((*source.shape, 3), dtype=np.uint8)
    for code, colour in SOURCE_COLOURS.items():
        out[source == code] = colour
    return out


def completion_preview(
    mesh: Mesh,
    caster: RayCaster,
    partial: np.ndarray,
    completed: np.ndarray,
    source: np.ndarray,
    rng: np.random.Generator,
    views: int = 3,
    resolution: int = 256,
) -> np.ndarray:
    """Sheet: partial texture, completed texture, texel sources; then `views` renders of the
    mesh with the partial texture (top) and the completed one (bottom)."""
    cameras = sample_global_cameras(views, rng, resolution=resolution)
    before, after = lit_renders(mesh, cameras, partial), lit_renders(mesh, cameras, completed)
    images = [partial, completed, source_image(source), *before, *after]
    labels = ["partial", "completed", "sources", *(["before"] * views), *(["after"] * views)]
    return contact_sheet(images, labels, cols=max(3, views), tile=256)


def fill_preview(
    mesh: Mesh,
    caster: RayCaster,
    before: np.ndarray,
    after: np.ndarray,
    selection: np.ndarray,
    raster: UVRaster,
    rng: np.random.Generator,
    resolution: int = 256,
    albedo: np.ndarray | None = None,
) -> np.ndarray:
    """Sheet: texture before, after, the selection ((T, T) bool, `raster` its UV raster);
    renders before and after from the global camera (of eight) that sees the most selected
    faces. With `albedo`, before and after are packed (metallic, roughness, 0) material and the
    renders show them lit on that base colour."""
    cameras = sample_global_cameras(8, rng, resolution=resolution)
    faces = np.zeros(len(mesh.faces), dtype=bool)
    faces[raster.face_id[selection & raster.mask]] = True

    def seen(camera: Camera) -> int:
        g = render_gbuffer(mesh, camera, caster)
        return int(np.count_nonzero(faces[g.face_id[g.mask]]))

    best = [max(cameras, key=seen)]
    shown = [(before, None), (after, None)] if albedo is None else [(albedo, before),
                                                                    (albedo, after)]
    images = [before, after, selection, *(lit_renders(mesh, best, *t)[0] for t in shown)]
    return contact_sheet(
        images, ["before", "after", "selection", "before", "after"], cols=3, tile=256
    )
