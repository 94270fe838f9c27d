"""Between an Image Editor's view and a view image's pixels: no bpy, so tested without Blender.

An Image Editor's `region.view2d` maps the region's pixels to view coordinates in which the
image spans [0, 1] x [0, 1] with v = 0 at its bottom row (`region_to_view`, `view_to_region`).
The server's pixels (the `rect` of POST .../brush) have x right and y down from the image's
top-left corner.
"""

from __future__ import annotations


def view_to_pixel(u: float, v: float, width: int, height: int) -> tuple[float, float]:
    """Image Editor view coordinates -> (x, y) in pixels of a width x height image, clamped to
    the image (a drag that leaves the image stops at its edge)."""
    return (min(max(u * width, 0.0), float(width)),
            min(max((1.0 - v) * height, 0.0), float(height)))


def pixel_to_view(x: float, y: float, width: int, height: int) -> tuple[float, float]:
    """(x, y) in pixels of a width x height image -> Image Editor view coordinates."""
    return x / width, 1.0 - y / height


def drag_rect(start: tuple[float, float], end: tuple[float, float]) -> tuple[float, ...]:
    """The rectangle (x0, y0, x1, y1), x0 <= x1 and y0 <= y1, a drag from `start` to `end`
    spans (pixels)."""
    (xa, ya), (xb, yb) = start, end
    return min(xa, xb), min(ya, yb), max(xa, xb), max(ya, yb)
