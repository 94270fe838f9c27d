"""A synthetic view for the de-lighting tests: an orthographic unit sphere seen along -Z, with
camera-frame (= world-frame) normals."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pytest


class SphereView(NamedTuple):
    normals: np.ndarray  # (H, W, 3) unit on the mask, 0 off it
    view_dirs: np.ndarray  # (H, W, 3) towards the camera, +Z
    mask: np.ndarray  # (H, W) bool


@pytest.fixture(scope="session")
def sphere_view() -> SphereView:
    size = 128
    y, x = np.mgrid[0:size, 0:size]
    u, v = (x + 0.5) / size * 2 - 1, 1 - (y + 0.5) / size * 2
    mask = u * u + v * v < 0.97
    z = np.sqrt(np.clip(1 - u * u - v * v, 0, 1))
    normals = np.dstack([u, v, z]) * mask[..., None]
    view_dirs = np.zeros_like(normals)
    view_dirs[..., 2] = 1.0
    return SphereView(normals, view_dirs, mask)
