"""Back-projection (R_mat^-1): round trips through R_mat, coverage, visibility, weights, fusion."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stages.geometry.backproject import PartialTexture, backproject, fuse, texel_surface
from stages.geometry.cameras import Camera
from stages.geometry.mesh import Mesh
from stages.geometry.raycast import RayCaster, render_gbuffer
from stages.geometry.sampling import sample_global_cameras
from stages.geometry.texture import render_material
from stages.geometry.uvraster import rasterize_uv
from tests.geometry.render_meshes import grid_plane, load_shared, smooth_texture, uv_sphere

HEAD_ON = math.cos(math.radians(60.0))


def _round_trip_errors(mesh: Mesh, texture: np.ndarray, cameras: list[Camera]) -> list[float]:
    """Per view: mean abs error (8-bit scale) of back-projected texels seen at < 60 degrees."""
    caster = RayCaster(mesh)
    size = texture.shape[0]
    texels = texel_surface(mesh, rasterize_uv(mesh, size))
    errors = []
    for cam in cameras:
        gb = render_gbuffer(mesh, cam, caster)
        view = render_material(gb, texture).albedo
        part = backproject(texels, cam, gb, view)
        to_cam = np.asarray(cam.position, dtype=np.float32)[:, None] - texels.points
        cos = np.sum(to_cam * texels.normals, axis=0) / np.linalg.norm(to_cam, axis=0)
        head_on = np.zeros(size * size, dtype=bool)
        head_on[texels.index[cos > HEAD_ON]] = True
        sel = head_on & (part.alpha.reshape(-1) > 0)
        assert sel.sum() > 0.5 * head_on.sum()  # most head-on texels are visible here
        diff = part.texture.reshape(-1, 3)[sel] - texture.reshape(-1, 3)[sel]
        errors.append(float(np.abs(diff).mean() * 255))
    return errors


def test_round_trip_on_a_sphere():
    cams = sample_global_cameras(3, np.random.default_rng(0), fov_y=0.7, resolution=384)
    errors = _round_trip_errors(uv_sphere(32, 64), smooth_texture(256), cams)
    assert max(errors) < 2.0, errors


def test_round_trip_on_spot_with_its_texture(shared_meshes):
    mesh, texture = load_shared(shared_meshes, "spot")
    cams = sample_global_cameras(
        3, np.random.default_rng(1), fov_y=math.radians(40), resolution=640
    )
    errors = _round_trip_errors(mesh, texture, cams)
    assert max(errors) < 2.0, errors


def _coverage(mesh: Mesh, size: int, n_cameras: int, resolution: int) -> float:
    caster = RayCaster(mesh)
    raster = rasterize_uv(mesh, size)
    texels = texel_surface(mesh, raster)
    ones = np.ones((resolution, resolution), dtype=np.float32)
    reached = np.zeros((size, size), dtype=bool)
    cams = sample_global_cameras(
        n_cameras, np.random.default_rng(2), fov_y=math.radians(40), resolution=resolution
    )
    for cam in cams:
        part = backproject(texels, cam, render_gbuffer(mesh, cam, caster), ones)
        reached |= part.alpha > 0
    return float(reached[raster.mask].mean())


def test_global_cameras_cover_a_sphere():
    assert _coverage(uv_sphere(24, 48), 128, 12, 192) >= 0.95


def test_global_cameras_cover_spot(shared_meshes):
    mesh, _ = load_shared(shared_meshes, "spot")
    assert _coverage(mesh, 256, 24, 384) >= 0.95


def _two_planes() -> Mesh:
    """A back plane at z = 0 (uv in the left half) and a smaller front plane at z = 0.3
    (uv in the right half) that hides the back plane's middle from a camera on +Z."""
    back = grid_plane(n=4, size=1.0)
    front = grid_plane(n=2, size=0.4)
    v = np.concatenate([back.vertices, front.vertices + np.array([0.0, 0.0, 0.3])])
    uv = np.concatenate([back.uv * (0.5, 1), front.uv * (0.5, 1) + np.array([0.5, 0.0])])
    faces = np.concatenate([back.faces, front.faces + len(back.vertices)])
    return Mesh(v, faces, uv)


def test_occluded_texels_receive_nothing():
    mesh = _two_planes()
    size = 64
    texels = texel_surface(mesh, rasterize_uv(mesh, size))
    cam = Camera((0, 0, 2.0), (0, 0, 0), (0, 1, 0), 0.7, 128, 128)
    gb = render_gbuffer(mesh, cam, RayCaster(mesh))
    alpha = backproject(texels, cam, gb, np.ones((128, 128), dtype=np.float32), erode=0).alpha
    x, y, z = (np.zeros(size * size, dtype=np.float32) for _ in range(3))
    for row, coord in zip(texels.points, (x, y, z), strict=True):
        coord[texels.index] = row
    covered = np.zeros(size * size, dtype=bool)
    covered[texels.index] = True
    alpha = alpha.reshape(-1)
    back, front = covered & (z < 0.1), covered & (z > 0.1)
    middle = (np.abs(x) < 0.15) & (np.abs(y) < 0.15)
    # the front plane (|x|, |y| < 0.2 at z = 0.3) hides the back plane's middle
    hidden = back & middle
    clear = back & ((np.abs(x) > 0.3) | (np.abs(y) > 0.3))
    assert hidden.sum() > 20 and clear.sum() > 200
    assert np.all(alpha[hidden] == 0)
    assert np.all(alpha[clear] == 1)
    assert np.all(alpha[front & middle] == 1)


def test_grazing_views_are_rejected_and_weights_are_cos_power():
    plane = grid_plane(n=2)
    texels = texel_surface(plane, rasterize_uv(plane, 32))
    caster = RayCaster(plane)
    image = np.full((64, 64, 3), 0.5, dtype=np.float32)
    for angle, seen in ((80.0, False), (60.0, True)):
        a = math.radians(angle)
        cam = Camera((3 * math.sin(a), 0, 3 * math.cos(a)), (0, 0, 0), (0, 1, 0), 0.5, 64, 64)
        part = backproject(
            texels, cam, render_gbuffer(plane, cam, caster), image, max_angle=math.radians(75)
        )
        assert (part.alpha.sum() > 0) == seen
    cam = Camera((0, 0, 3.0), (0, 0, 0), (0, 1, 0), 0.5, 64, 64)
    part = backproject(texels, cam, render_gbuffer(plane, cam, caster), image, power=3.0)
    got = part.alpha > 0
    assert got.mean() > 0.85  # all but the outer ring, which the silhouette erosion trims
    p = np.zeros((32 * 32, 3), dtype=np.float32)
    p[texels.index] = texels.points.T
    to_cam = np.asarray(cam.position) - p.reshape(32, 32, 3)[got]
    cos = to_cam[:, 2] / np.linalg.norm(to_cam, axis=1)
    np.testing.assert_allclose(part.weight[got], cos**3, atol=1e-5)
    np.testing.assert_allclose(part.texture[got], 0.5, atol=1e-6)
    assert np.all(part.weight[~got] == 0) and np.all(part.texture[~got] == 0)


def test_erosion_trims_the_silhouette():
    sphere = uv_sphere(24, 48)
    texels = texel_surface(sphere, rasterize_uv(sphere, 128))
    cam = Camera((0, 0, 2.0), (0, 0, 0), (0, 1, 0), 0.7, 96, 96)
    gb = render_gbuffer(sphere, cam, RayCaster(sphere))
    image = np.ones((96, 96), dtype=np.float32)
    counts = [
        backproject(texels, cam, gb, image, max_angle=math.radians(89), erode=e).alpha.sum()
        for e in (0, 1, 3)
    ]
    assert counts[0] > counts[1] > counts[2] > 0


def test_any_channel_count_and_image_resolution():
    sphere = uv_sphere(16, 32)
    texels = texel_surface(sphere, rasterize_uv(sphere, 64))
    cam = Camera((0, 0.5, 1.8), (0, 0, 0), (0, 1, 0), 0.8, 64, 64)
    gb = render_gbuffer(sphere, cam, RayCaster(sphere))
    scalar = backproject(texels, cam, gb, np.full((64, 64), 0.25, dtype=np.float32))
    assert scalar.texture.shape == (64, 64)
    np.testing.assert_allclose(scalar.texture[scalar.alpha > 0], 0.25, atol=1e-6)
    five = backproject(texels, cam, gb, np.tile(np.arange(5, dtype=np.float32), (64, 64, 1)))
    assert five.texture.shape == (64, 64, 5)
    np.testing.assert_allclose(
        five.texture[five.alpha > 0],
        np.tile(np.arange(5), (int((five.alpha > 0).sum()), 1)),
        atol=1e-5,
    )
    # an image at twice the camera resolution (e.g. upscaled): same texels, same values
    ramp = np.linspace(0, 1, 128, dtype=np.float32)[None, :].repeat(128, 0)
    hi = backproject(texels, cam, gb, ramp)
    lo = backproject(texels, cam, gb, ramp.reshape(64, 2, 64, 2).mean(axis=(1, 3)))
    np.testing.assert_array_equal(hi.alpha, lo.alpha)
    assert np.abs(hi.texture - lo.texture).max() < 0.02
    with pytest.raises(ValueError, match="aspect"):
        backproject(texels, cam, gb, np.zeros((64, 32), dtype=np.float32))
    with pytest.raises(ValueError, match="rendered from this camera"):
        small = Camera(cam.position, cam.look_at, cam.up, cam.fov_y, 32, 32)
        backproject(texels, small, gb, np.zeros((32, 32), dtype=np.float32))


def test_fuse_is_a_weighted_average():
    a = PartialTexture(
        np.full((2, 2, 1), 1.0, np.float32),
        np.array([[1, 1], [0, 0]], np.float32),
        np.array([[1.0, 3.0], [0, 0]], np.float32),
    )
    b = PartialTexture(
        np.full((2, 2, 1), 3.0, np.float32),
        np.array([[1, 0], [1, 0]], np.float32),
        np.array([[1.0, 0], [2.0, 0]], np.float32),
    )
    fused = fuse([a, b])
    np.testing.assert_allclose(fused.texture[..., 0], [[2.0, 1.0], [3.0, 0.0]])
    np.testing.assert_array_equal(fused.alpha, [[1, 1], [1, 0]])
    np.testing.assert_allclose(fused.weight, [[2.0, 3.0], [2.0, 0.0]])
    with pytest.raises(ValueError, match="at least one"):
        fuse([])
    with pytest.raises(ValueError, match="share one shape"):
        fuse([a, PartialTexture(np.zeros((3, 3, 1)), np.zeros((3, 3)), np.zeros((3, 3)))])
