"""Control images for view generators, derived from a geometry buffer (no file I/O)."""

from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np

from stages.geometry.raycast import GBuffer


class ControlImages(NamedTuple):
    """normal_rgb    : (H, W, 3) float32 camera-frame normals as (n + 1) / 2, 0 off the mesh
    depth         : (H, W) float32 camera-space depth, 0 off the mesh
    inverse_depth : (H, W) float32 in [0, 1]: 1 at the nearest point, 0.1 at the farthest,
                    0 off the mesh (the "white is near" convention of depth ControlNets)
    canny         : (H, W) float32 {0, 1} edges of the normal and depth renders
    """

    normal_rgb: np.ndarray
    depth: np.ndarray
    inverse_depth: np.ndarray
    canny: np.ndarray


def control_images(g: GBuffer, canny_low: int = 40, canny_high: int = 120) -> ControlImages:
    mask = g.mask
    normal_rgb = np.where(mask[..., None], (g.normal_cam + 1.0) / 2.0, 0.0).astype(np.float32)
    depth = np.where(mask, g.depth, 0.0).astype(np.float32)
    inverse = np.zeros_like(depth)
    if mask.any():
        near, far = float(depth[mask].min()), float(depth[mask].max())
        span = max(far - near, 1e-6)
        inverse[mask] = 1.0 - 0.9 * (depth[mask] - near) / span
    edges = np.zeros(mask.shape, dtype=bool)
    for channel in (*np.moveaxis(normal_rgb, 2, 0), inverse):
        edges |= cv2.Canny(np.round(channel * 255).astype(np.uint8), canny_low, canny_high) > 0
    return ControlImages(normal_rgb, depth, inverse, edges.astype(np.float32))
