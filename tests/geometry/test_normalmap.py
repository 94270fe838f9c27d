"""Tangent frames and tangent-space normal maps in the geometry buffer."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stages.geometry.cameras import Camera
from stages.geometry.mesh import Mesh
from stages.geometry.raycast import RayCaster, render_gbuffer
from stages.geometry.tangents import apply_normal_map, vertex_tangents
from tests.geometry.render_meshes import grid_plane, uv_sphere

TILT = math.radians(30.0)


def _half_map(size: int, tilt: tuple[float, float, float]) -> np.ndarray:
    """Normal map whose left half (u < 0.5) holds `tilt`, right half flat (0, 0, 1)."""
    nm = np.zeros((size, size, 3), dtype=np.float32)
    nm[...] = (0.0, 0.0, 1.0)
    nm[:, : size // 2] = tilt
    return nm


def _head_on(mesh: Mesh) -> tuple:
    cam = Camera((0, 0, 2.0), (0, 0, 0), (0, 1, 0), 0.45, 41, 41)
    return render_gbuffer(mesh, cam, RayCaster(mesh))


@pytest.mark.parametrize(
    ("mirrored", "tilt", "expected"),
    [
        (False, (math.sin(TILT), 0, math.cos(TILT)), (math.sin(TILT), 0, math.cos(TILT))),
        (False, (0, math.sin(TILT), math.cos(TILT)), (0, math.sin(TILT), math.cos(TILT))),
        # a mirrored chart flips the tangent (u grows towards -x) but not the bitangent
        (True, (math.sin(TILT), 0, math.cos(TILT)), (-math.sin(TILT), 0, math.cos(TILT))),
        (True, (0, math.sin(TILT), math.cos(TILT)), (0, math.sin(TILT), math.cos(TILT))),
    ],
)
def test_normal_map_on_plane_perturbs_only_the_bumped_half(mirrored, tilt, expected):
    mesh = grid_plane(n=4, mirrored=mirrored, normal_map=_half_map(32, tilt))
    gb = _head_on(mesh)
    assert gb.mask.all()
    u = gb.uv[..., 0]
    bumped, flat = u < 0.45, u > 0.55
    assert bumped.sum() > 200 and flat.sum() > 200
    np.testing.assert_allclose(
        gb.normal_cam[bumped], np.broadcast_to(expected, (bumped.sum(), 3)), atol=1e-5
    )
    np.testing.assert_allclose(
        gb.normal_cam[flat], np.broadcast_to((0, 0, 1), (flat.sum(), 3)), atol=1e-6
    )
    # camera frame = world frame for this camera
    np.testing.assert_allclose(gb.normal_world, gb.normal_cam, atol=1e-6)


def test_flat_normal_map_leaves_sphere_normals_unchanged_and_a_bump_changes_them():
    size = 256
    rows = np.arange(size)
    v = 1 - (rows + 0.5) / size
    u = (np.arange(size) + 0.5) / size
    # bumps in a band around the equator (0.4 < v < 0.6), flat elsewhere
    slope = 0.5 * np.sin(2 * np.pi * 8 * u)[None, :] * ((v > 0.4) & (v < 0.6))[:, None]
    nm = np.stack([slope, np.zeros_like(slope), np.ones_like(slope)], axis=-1)
    nm = (nm / np.linalg.norm(nm, axis=-1, keepdims=True)).astype(np.float32)
    plain_mesh = uv_sphere(32, 64)
    bumped_mesh = Mesh(plain_mesh.vertices, plain_mesh.faces, plain_mesh.uv, normal_map=nm)
    cam = Camera((0.4, 0.2, 2.0), (0, 0, 0), (0, 1, 0), 0.6, 96, 96)
    plain = render_gbuffer(plain_mesh, cam, RayCaster(plain_mesh))
    bumped = render_gbuffer(bumped_mesh, cam, RayCaster(bumped_mesh))
    np.testing.assert_array_equal(plain.mask, bumped.mask)
    pv = plain.uv[..., 1]
    flat = plain.mask & ((pv < 0.38) | (pv > 0.62))
    np.testing.assert_allclose(bumped.normal_cam[flat], plain.normal_cam[flat], atol=1e-5)
    # in the band, the normal tilts along the tangent (east, dP/du) by the map's slope
    band = plain.mask & (pv > 0.42) & (pv < 0.58)
    p = plain.position[band].astype(np.float64)
    east = np.stack([p[:, 2], np.zeros(len(p)), -p[:, 0]], axis=1)
    east /= np.linalg.norm(east, axis=1, keepdims=True)
    along = np.sum(bumped.normal_world[band] * east, axis=1)
    phi = np.arctan2(p[:, 0], p[:, 2]) % (2 * np.pi)
    s = 0.5 * np.sin(8 * phi)
    expected = s / np.sqrt(1 + s**2)
    assert np.abs(along - expected).max() < 0.05
    assert np.abs(along).max() > 0.4  # really perturbed


def test_vertex_tangents_on_planes():
    plain = grid_plane(n=2)
    t = vertex_tangents(plain.vertices, plain.faces, plain.uv, plain.vertex_normals)
    np.testing.assert_allclose(t, np.broadcast_to([1, 0, 0, 1], t.shape), atol=1e-12)
    mirrored = grid_plane(n=2, mirrored=True)
    t = vertex_tangents(mirrored.vertices, mirrored.faces, mirrored.uv, mirrored.vertex_normals)
    np.testing.assert_allclose(t, np.broadcast_to([-1, 0, 0, -1], t.shape), atol=1e-12)


def test_vertex_tangents_are_unit_and_orthogonal_on_a_sphere():
    sphere = uv_sphere(16, 32)
    t = vertex_tangents(sphere.vertices, sphere.faces, sphere.uv, sphere.vertex_normals)
    np.testing.assert_allclose(np.linalg.norm(t[:, :3], axis=1), 1.0, atol=1e-9)
    np.testing.assert_allclose(np.sum(t[:, :3] * sphere.vertex_normals, axis=1), 0.0, atol=1e-9)
    assert set(np.unique(t[:, 3])) <= {-1.0, 1.0}


def test_apply_normal_map_flat_is_identity_and_checks_shapes():
    rng = np.random.default_rng(0)
    n = rng.normal(size=(20, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    tangent = np.c_[np.cross(n, rng.normal(size=(20, 3))), np.ones(20)]
    flat = np.broadcast_to([0.0, 0.0, 1.0], (20, 3))
    np.testing.assert_allclose(apply_normal_map(n, tangent, flat), n, atol=1e-6)
    with pytest.raises(ValueError, match=r"tangents \(n, 4\)"):
        apply_normal_map(n, tangent[:, :3], flat)
