"""Picking faces on a view image: the faces a view's camera sees inside a rectangle of its image.

`gloss serve` turns a rectangle an artist drags on a view image into the face list of a brush
from that view. Frames are those of `stages.geometry.cameras`: pixels have x to the right and y
down, row 0 at the top, and the centre of the pixel in row r, column c is (c + 0.5, r + 0.5).
A pixel is inside the rectangle when its centre is (left and top edges included, right and
bottom edges not), so `(x0, y0, x1, y1)` in whole pixels holds rows y0..y1-1 and columns
x0..x1-1, as `image[y0:y1, x0:x1]` does.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

from stages.geometry.cameras import Camera
from stages.geometry.mesh import Mesh
from stages.geometry.raycast import RayCaster


def faces_in_rect(
    mesh: Mesh,
    camera: Camera,
    caster: RayCaster,
    rect: Sequence[float],
    resolution: tuple[int, int],
) -> np.ndarray:
    """Faces the camera sees at a pixel centre inside `rect` of an image of `resolution`.

    mesh       : the working mesh (world frame)
    camera     : the view's camera
    caster     : `RayCaster(mesh)` for this same mesh object
    rect       : (x0, y0, x1, y1) float pixel coordinates of the image, x0 < x1, y0 < y1,
                 inside [0, width] x [0, height]
    resolution : (width, height) of the image the rectangle is drawn on, of the camera's aspect
                 ratio (the camera is cast at that size: same field of view, other pixels)
    returns    : (k,) int64 sorted face indices; empty when the rectangle holds background only
    """
    if caster.mesh is not mesh:
        raise ValueError(
            "caster was built for a different mesh: build RayCaster(mesh) once per mesh and "
            "pass it together with that mesh"
        )
    width, height = (int(n) for n in resolution)
    if width < 1 or height < 1 or width * camera.height != height * camera.width:
        raise ValueError(
            f"resolution must be a positive (width, height) of the camera's aspect ratio "
            f"{camera.width}:{camera.height}, got {tuple(resolution)}: pass the size of the "
            "view image the rectangle is drawn on"
        )
    try:
        box = np.asarray(rect, dtype=np.float64)
    except (TypeError, ValueError):
        box = np.empty(0)
    if box.shape != (4,) or not np.all(np.isfinite(box)):
        raise ValueError(
            f"the rectangle must be 4 finite numbers (x0, y0, x1, y1), got {rect!r}"
        )
    x0, y0, x1, y1 = (float(v) for v in box)
    shown = f"the rectangle ({x0:g}, {y0:g}, {x1:g}, {y1:g})"
    if not (0.0 <= x0 < x1 <= width and 0.0 <= y0 < y1 <= height):
        raise ValueError(
            f"{shown} must have x0 < x1 and y0 < y1 and lie inside the {width} x {height} "
            "image: drag it within the image"
        )
    # 1. The pixels whose centres c + 0.5 fall in [x0, x1) x [y0, y1).
    c0, c1 = math.ceil(x0 - 0.5), math.ceil(x1 - 0.5)
    r0, r1 = math.ceil(y0 - 0.5), math.ceil(y1 - 0.5)
    if c1 <= c0 or r1 <= r0:
        raise ValueError(
            f"{shown} holds no pixel centre of the {width} x {height} image: drag a larger "
            "rectangle"
        )
    # 2. Cast their rays at the image's size and keep the faces hit.
    rays = dataclasses.replace(camera, width=width, height=height).rays()
    hits = caster.intersect(
        rays.origins[r0:r1, c0:c1].reshape(-1, 3), rays.directions[r0:r1, c0:c1].reshape(-1, 3)
    )["primID"]
    return np.unique(hits[hits >= 0]).astype(np.int64)
