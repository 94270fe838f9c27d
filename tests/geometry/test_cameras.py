"""Cameras: matrix conventions, rays, projection round trips, serialisation, errors, samplers."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from stages.geometry.cameras import Camera
from stages.geometry.sampling import (
    UNIT_CUBE_RADIUS,
    face_sampling_weights,
    sample_global_cameras,
    visible_pixel_counts,
)

CUBE_CORNERS = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])


def test_view_matrix_of_camera_on_z_axis_is_a_translation():
    cam = Camera((0, 0, 2), (0, 0, 0), (0, 1, 0), 0.8, 64, 48)
    expected = np.eye(4)
    expected[2, 3] = -2.0
    np.testing.assert_allclose(cam.view_matrix(), expected, atol=1e-15)


def test_view_matrix_axes_follow_opengl():
    # Camera on +X looking at the origin: it looks down its -Z, world +Y is image up and
    # world -Z is to the right.
    cam = Camera((2, 0, 0), (0, 0, 0), (0, 1, 0), 0.8, 64, 64)
    view = cam.view_matrix()

    def to_cam(p):
        return (view @ np.append(p, 1.0))[:3]

    np.testing.assert_allclose(to_cam([0, 0, 0]), [0, 0, -2], atol=1e-12)
    np.testing.assert_allclose(to_cam([0, 0, -1]) - to_cam([0, 0, 0]), [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(to_cam([0, 1, 0]) - to_cam([0, 0, 0]), [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(cam.forward, [-1, 0, 0], atol=1e-12)
    # rotation is orthonormal and right-handed
    np.testing.assert_allclose(cam.rotation @ cam.rotation.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(cam.rotation) == pytest.approx(1.0)


def test_up_need_not_be_orthogonal():
    tilted = Camera((0, 0, 2), (0, 0, 0), (0, 1, 1), 0.8, 32, 32)
    straight = Camera((0, 0, 2), (0, 0, 0), (0, 1, 0), 0.8, 32, 32)
    np.testing.assert_allclose(tilted.view_matrix(), straight.view_matrix(), atol=1e-12)


def test_projection_matrix_matches_project_and_maps_near_far():
    rng = np.random.default_rng(1)
    cam = Camera((0.3, 1.2, 1.9), (0.05, -0.1, 0.0), (0, 1, 0), 0.7, 80, 60)
    near, far = 0.1, 10.0
    proj = cam.projection_matrix(near, far)
    pts = rng.uniform(-0.5, 0.5, size=(50, 3))
    clip = (proj @ cam.view_matrix() @ np.c_[pts, np.ones(50)].T).T
    ndc = clip[:, :3] / clip[:, 3:]
    pixels = np.stack([(ndc[:, 0] + 1) / 2 * cam.width, (1 - ndc[:, 1]) / 2 * cam.height], 1)
    projection = cam.project(pts)
    np.testing.assert_allclose(pixels, projection.pixels, atol=1e-9)
    for depth, expected in ((near, -1.0), (far, 1.0)):
        c = proj @ np.array([0.0, 0.0, -depth, 1.0])
        assert c[2] / c[3] == pytest.approx(expected)
    with pytest.raises(ValueError, match="0 < near < far"):
        cam.projection_matrix(1.0, 0.5)


def test_project_unproject_round_trip():
    rng = np.random.default_rng(2)
    cam = Camera((1.5, 0.4, -1.1), (0, 0, 0), (0, 1, 0), 0.6, 100, 70)
    pts = rng.uniform(-0.5, 0.5, size=(200, 3))
    proj = cam.project(pts)
    assert np.all(proj.depth > 0)
    np.testing.assert_allclose(cam.unproject(proj.pixels, proj.depth), pts, atol=1e-12)
    # depth is along the viewing axis, not the distance to the camera
    np.testing.assert_allclose(proj.depth, (pts - cam.position) @ cam.forward, atol=1e-12)
    np.testing.assert_allclose(cam.project(np.array([[0.0, 0.0, 0.0]])).pixels, [[50, 35]])


def test_rays_go_through_pixel_centres_row_zero_at_top():
    cam = Camera((0.2, 0.5, 2.0), (0, 0, 0), (0, 1, 0), 0.9, 7, 5)
    rays = cam.rays()
    assert rays.directions.shape == (5, 7, 3) and rays.directions.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(rays.directions, axis=2), 1.0, atol=1e-6)
    np.testing.assert_allclose(rays.origins, np.broadcast_to(cam.position, (5, 7, 3)), atol=1e-6)
    # odd size: the centre pixel's ray is the optical axis
    np.testing.assert_allclose(rays.directions[2, 3], cam.forward, atol=1e-6)
    points = (rays.origins + 3.0 * rays.directions).reshape(-1, 3).astype(np.float64)
    rows, cols = np.mgrid[0:5, 0:7]
    centres = np.stack([cols + 0.5, rows + 0.5], axis=-1).reshape(-1, 2)
    np.testing.assert_allclose(cam.project(points).pixels, centres, atol=1e-4)
    # row 0 is the top: its rays point up in the camera frame
    assert (cam.rotation @ rays.directions[0, 3])[1] > 0
    sub = cam.rays(supersample=3).directions
    assert sub.shape == (15, 21, 3)
    np.testing.assert_allclose(sub[3 * 2 + 1, 3 * 3 + 1], cam.forward, atol=1e-6)


def test_to_dict_from_dict_json_round_trip():
    cam = Camera((0.1, 0.2, 2.5), (0, 0.1, 0), (0, 1, 0), 0.55, 256, 128)
    again = Camera.from_dict(json.loads(json.dumps(cam.to_dict())))
    assert again == cam
    assert cam.to_dict()["position"] == [0.1, 0.2, 2.5]
    with pytest.raises(ValueError, match=r"missing \['height'\]"):
        Camera.from_dict({k: v for k, v in cam.to_dict().items() if k != "height"})


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"up": (0, 1, 0), "position": (0, 3, 0)}, "parallel to the viewing direction"),
        ({"up": (0, 0, 0)}, "parallel to the viewing direction"),
        ({"fov_y": 0.0}, r"fov_y must be in \(0, pi\)"),
        ({"fov_y": 40.0}, "pass radians"),
        ({"width": 0}, "width must be a positive integer"),
        ({"height": 12.5}, "height must be a positive integer"),
        ({"position": (0, 0, 0)}, "same point"),
        ({"look_at": (0, np.nan, 0)}, "3 finite numbers"),
    ],
)
def test_bad_cameras_raise_clear_errors(kwargs, message):
    args = {
        "position": (0, 0, 2),
        "look_at": (0, 0, 0),
        "up": (0, 1, 0),
        "fov_y": 0.8,
        "width": 32,
        "height": 32,
    }
    args.update(kwargs)
    with pytest.raises(ValueError, match=message):
        Camera(**args)


def test_global_cameras_frame_the_unit_cube_within_the_elevation_band():
    rng = np.random.default_rng(3)
    lo, hi = math.radians(-20), math.radians(50)
    cams = sample_global_cameras(40, rng, (lo, hi), fov_y=0.6, resolution=128)
    assert len(cams) == 40
    for cam in cams:
        p = np.asarray(cam.position)
        assert np.linalg.norm(p) == pytest.approx(UNIT_CUBE_RADIUS / math.sin(0.3))
        assert lo <= math.asin(p[1] / np.linalg.norm(p)) <= hi
        proj = cam.project(CUBE_CORNERS)
        assert np.all((proj.pixels >= 0) & (proj.pixels <= 128)), "cube corner out of view"
        assert cam.look_at == (0.0, 0.0, 0.0) and (cam.width, cam.height) == (128, 128)


def _directions(cams: list[Camera]) -> np.ndarray:
    p = np.array([c.position for c in cams])
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def test_global_cameras_spread_evenly_and_are_seeded():
    full = (-math.pi / 2 + 1e-3, math.pi / 2 - 1e-3)
    d = _directions(sample_global_cameras(100, np.random.default_rng(4), full))
    angles = np.arccos(np.clip(d @ d.T, -1, 1)) + np.eye(100) * 10
    nearest = angles.min(axis=1)
    # a Fibonacci lattice: nearest-neighbour spacing is nearly uniform (random points: ~0.3)
    assert nearest.min() > 0.6 * nearest.mean()
    a = _directions(sample_global_cameras(10, np.random.default_rng(5)))
    b = _directions(sample_global_cameras(10, np.random.default_rng(5)))
    c = _directions(sample_global_cameras(10, np.random.default_rng(6)))
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    np.testing.assert_allclose(a[:, 1], c[:, 1])  # the seed only turns the lattice about +Y


def test_global_camera_errors():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="elevation_range must satisfy"):
        sample_global_cameras(4, rng, (0.0, math.pi / 2))
    with pytest.raises(ValueError, match="positive integer"):
        sample_global_cameras(0, rng)


def test_face_sampling_weights_balance_area_and_pixels():
    w = face_sampling_weights(np.array([1.0, 4.0, 1.0, 2.0]), np.array([4, 1, 0, 2]))
    np.testing.assert_allclose(w, np.array([2.0, 2.0, 0.0, 2.0]) / 6.0)
    np.testing.assert_array_equal(face_sampling_weights(np.ones(3), np.zeros(3)), np.zeros(3))
    with pytest.raises(ValueError, match=r"both be \(F,\)"):
        face_sampling_weights(np.ones(3), np.ones(4))


def test_visible_pixel_counts_with_known_mask():
    face_id = np.array([[0, 0, -1], [2, 2, 2]])
    np.testing.assert_array_equal(visible_pixel_counts(face_id, 4), [2, 0, 3, 0])
    known = np.array([[1.0, 0.0, 1.0], [0.0, 1.0, 1.0]])
    np.testing.assert_array_equal(visible_pixel_counts(face_id, 4, known), [1, 0, 2, 0])
    with pytest.raises(ValueError, match="mesh has 2 faces"):
        visible_pixel_counts(face_id, 2)
