"""Fixtures for the view-generation tests: a real mesh in the working frame and a tiny
procedural one."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from stages.geometry.mesh import Mesh


def to_working_frame(vertices: np.ndarray) -> np.ndarray:
    """Centre at the origin and scale the longest side to 1 (the unit cube)."""
    v = np.asarray(vertices, dtype=np.float64)
    lo, hi = v.min(axis=0), v.max(axis=0)
    return (v - (lo + hi) / 2) / (hi - lo).max()


@pytest.fixture(scope="session")
def fish(shared_meshes) -> Mesh:
    """The fish (Blub), 14,208 faces, seam-split as trimesh loads it, in the unit cube."""
    tm = trimesh.load(shared_meshes / "fish" / "fish.obj", process=False, force="mesh")
    return Mesh(to_working_frame(tm.vertices), tm.faces, tm.visual.uv)


@pytest.fixture(scope="session")
def bumpy_sphere() -> Mesh:
    """A sphere of radius 0.4 with 8 x 4 sinusoidal bumps (radius +-8%), 5,120 faces."""
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    u = sphere.vertices / np.linalg.norm(sphere.vertices, axis=1, keepdims=True)
    bump = np.sin(8 * np.arctan2(u[:, 2], u[:, 0])) * np.cos(4 * np.arcsin(u[:, 1]))
    return Mesh(u * 0.4 * (1 + 0.08 * bump)[:, None], sphere.faces, np.zeros((len(u), 2)))
