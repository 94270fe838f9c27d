"""Picking faces on a view image: the faces a view's camera sees inside an outline on its image.

`gloss serve` turns a region an artist draws on a view image (a rectangle or a free-hand lasso)
into the face list of a brush from that view. Both are one thing here: a closed polygon in the
image's pixels, a rectangle being the polygon of its 4 corners (`rect_polygon`). Frames are
those of `stages.geometry.cameras`: pixels have x to the right and y down, row 0 at the top,
and the centre of the pixel in row r, column c is (c + 0.5, r + 0.5).

A pixel is inside the polygon when its centre is, by the even-odd rule (matplotlib's
`Path.contains_points`): where a lasso crosses itself, a part it encircles twice is outside, as
the page draws it. A centre exactly on an edge counts when the point a millionth of a pixel to
its right and 0.62 millionths below it is inside (an irrational slope: no outline through pixel
centres runs along it), so a rectangle holds its left and top edges and not its right and
bottom ones: `(x0, y0, x1, y1)` in whole pixels holds rows y0..y1-1 and columns x0..x1-1, as
`image[y0:y1, x0:x1]` does.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np
from matplotlib.path import Path

from stages.geometry.cameras import Camera
from stages.geometry.mesh import Mesh
from stages.geometry.raycast import RayCaster

# pixels: a centre on an edge is tested this far right of and below itself (an irrational slope,
# so that no outline through pixel centres runs along the offset)
TIE = np.array([1.0, (math.sqrt(5) - 1) / 2]) * 1e-6


def rect_polygon(rect: Sequence[float]) -> np.ndarray:
    """The (4, 2) float64 polygon of a rectangle (x0, y0, x1, y1), x0 < x1 and y0 < y1, in
    pixel coordinates: its corners, clockwise on the image from the top-left one."""
    try:
        box = np.asarray(rect, dtype=np.float64)
    except (TypeError, ValueError):
        box = np.empty(0)
    if box.shape != (4,) or not np.all(np.isfinite(box)):
        raise ValueError(
            f"the rectangle must be 4 finite numbers (x0, y0, x1, y1), got {rect!r}"
        )
    x0, y0, x1, y1 = (float(v) for v in box)
    if not (x0 < x1 and y0 < y1):
        raise ValueError(
            f"the rectangle ({x0:g}, {y0:g}, {x1:g}, {y1:g}) must have x0 < x1 and y0 < y1: "
            "give its top-left corner first"
        )
    return np.array([(x0, y0), (x1, y0), (x1, y1), (x0, y1)])


def faces_in_polygon(
    mesh: Mesh,
    camera: Camera,
    caster: RayCaster,
    polygon: Sequence[Sequence[float]],
    resolution: tuple[int, int],
) -> np.ndarray:
    """Faces the camera sees at a pixel centre inside `polygon` on an image of `resolution`.

    mesh       : the working mesh (world frame)
    camera     : the view's camera
    caster     : `RayCaster(mesh)` for this same mesh object
    polygon    : (n, 2) float pixel coordinates (x, y) of the image, n >= 3, inside
                 [0, width] x [0, height]; closed (the last point joins the first), either
                 winding, may cross itself
    resolution : (width, height) of the image the polygon is drawn on, of the camera's aspect
                 ratio (the camera is cast at that size: same field of view, other pixels)
    returns    : (k,) int64 sorted face indices; empty when the polygon holds background only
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
            "view image the region is drawn on"
        )
    try:
        points = np.asarray(polygon, dtype=np.float64)
    except (TypeError, ValueError):
        points = np.empty(0)
    if points.ndim != 2 or points.shape[0] < 3 or points.shape[1] != 2 or not np.all(
        np.isfinite(points)
    ):
        shown = repr(polygon)
        raise ValueError(
            "the outline must be 3 or more points (x, y) of finite numbers, got "
            f"{shown if len(shown) <= 80 else shown[:77] + '...'}"
        )
    outside = np.flatnonzero((points < 0).any(axis=1) | (points[:, 0] > width)
                             | (points[:, 1] > height))
    if outside.size:
        x, y = points[outside[0]]
        raise ValueError(
            f"point {outside[0]} ({x:g}, {y:g}) of the outline is not inside the {width} x "
            f"{height} image: draw within the image"
        )
    # 1. The pixels whose centres fall inside, among those of the polygon's bounding box.
    c0, r0 = np.ceil(points.min(axis=0) - 0.5 - TIE).astype(int)
    c1, r1 = np.ceil(points.max(axis=0) - 0.5 - TIE).astype(int)
    rows, cols = np.mgrid[r0:r1, c0:c1]
    centres = np.stack([cols.ravel(), rows.ravel()], axis=1) + 0.5 + TIE
    inside = Path(points).contains_points(centres).reshape(rows.shape)
    if not inside.any():
        lo, hi = points.min(axis=0), points.max(axis=0)
        raise ValueError(
            f"the outline (x {lo[0]:g}-{hi[0]:g}, y {lo[1]:g}-{hi[1]:g}) holds no pixel centre "
            f"of the {width} x {height} image: draw a larger region"
        )
    # 2. Cast their rays at the image's size and keep the faces hit.
    rays = dataclasses.replace(camera, width=width, height=height).rays()
    origins = rays.origins[r0:r1, c0:c1][inside]
    directions = rays.directions[r0:r1, c0:c1][inside]
    hits = caster.intersect(origins, directions)["primID"]
    return np.unique(hits[hits >= 0]).astype(np.int64)
