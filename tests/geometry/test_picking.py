"""Faces a view's camera sees inside a region of its image (`stages.geometry.picking`): a
rectangle (the polygon of its corners) or a free-hand outline."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stages.geometry.cameras import Camera
from stages.geometry.picking import faces_in_polygon, rect_polygon
from stages.geometry.raycast import RayCaster, render_gbuffer
from tests.geometry.render_meshes import grid_plane

# A 1 x 1 plane of 8 x 8 cells (128 faces) facing a 64 x 48 camera 2 units away: it covers
# about x 15-49, y 7-41 of the image; world +x is image right, world +y image up.
CAMERA = Camera((0.0, 0.0, 2.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), math.radians(40), 64, 48)


@pytest.fixture(scope="module")
def plane():
    mesh = grid_plane(n=8, size=1.0)
    return mesh, RayCaster(mesh), render_gbuffer(mesh, CAMERA, RayCaster(mesh))


def _projected(mesh, camera):
    """(F, 3, 2) pixel coordinates of every face's corners."""
    return camera.project(mesh.vertices).pixels[mesh.faces]


def _rect(plane, rect, resolution=(64, 48)):
    mesh, caster, _ = plane
    return faces_in_polygon(mesh, CAMERA, caster, rect_polygon(rect), resolution)


def _seen(g, mask):
    """The faces the geometry buffer holds at the pixels of a (48, 64) bool mask."""
    seen = np.unique(g.face_id[mask])
    return seen[seen >= 0]


def _centres():
    """(48, 64) x and y of the pixel centres."""
    rows, cols = np.mgrid[0:48, 0:64]
    return cols + 0.5, rows + 0.5


def test_a_rectangle_gives_the_faces_seen_at_its_pixels(plane):
    mesh, _, g = plane
    rect = (5, 20, 40, 30)  # a wide, short band: columns 5-39, rows 20-29
    faces = _rect(plane, rect)
    seen = np.unique(g.face_id[20:30, 5:40])
    assert faces.dtype == np.int64 and np.array_equal(faces, seen[seen >= 0])
    corners = _projected(mesh, CAMERA)
    assert faces.size and np.all(corners[faces, :, 0].min(axis=1) < 40)  # none right of it
    assert np.all(corners[faces, :, 1].min(axis=1) < 30)  # none below it
    assert np.all(corners[faces, :, 1].max(axis=1) > 20)  # none above it
    centre = corners.mean(axis=1)
    inside = (centre[:, 0] > 17) & (centre[:, 0] < 38) & (centre[:, 1] > 22) & (centre[:, 1] < 28)
    assert inside.sum() > 10 and set(np.flatnonzero(inside)) <= set(faces)


def test_a_rectangle_holds_its_left_and_top_edges_not_its_right_and_bottom(plane):
    """Edges through pixel centres: (20.5, 10.5, 30.5, 20.5) holds columns 20-29, rows 10-19."""
    _, _, g = plane
    assert np.array_equal(_rect(plane, (20.5, 10.5, 30.5, 20.5)), _seen(g, np.s_[10:20, 20:30]))
    assert np.array_equal(_rect(plane, (24.5, 10.5, 25.5, 11.5)), _seen(g, np.s_[10:11, 24:25]))


def test_the_whole_image_sees_every_face_and_a_corner_none(plane):
    mesh, _, _ = plane
    assert np.array_equal(_rect(plane, (0, 0, 64, 48)), np.arange(len(mesh.faces)))
    assert _rect(plane, (0, 0, 6, 6)).size == 0  # background


def test_an_image_of_another_size_is_cast_at_its_own_pixels(plane):
    """Twice the camera's size: the rectangle is in that image's pixels, the same region."""
    mesh, caster, _ = plane
    big = _rect(plane, (10, 20, 64, 60), (128, 96))
    g = render_gbuffer(mesh, Camera(CAMERA.position, CAMERA.look_at, CAMERA.up, CAMERA.fov_y,
                                    128, 96), caster)
    seen = np.unique(g.face_id[20:60, 10:64])
    assert np.array_equal(big, seen[seen >= 0])
    small = _rect(plane, (5, 10, 32, 30))
    assert len(set(big) ^ set(small)) < 0.2 * len(small)  # the same faces but for the edges


def test_a_lasso_gives_the_faces_seen_inside_it_not_its_bounding_box(plane):
    """A diamond drawn with 200 points, either way round: the faces seen at the pixel centres
    with |x - 32| + |y - 24| < 14.3 (no centre on its edges), fewer than its bounding box's."""
    mesh, caster, g = plane
    t = np.linspace(0.0, 4.0, 200, endpoint=False)  # 4 sides of 50 points each
    side, f = np.floor(t).astype(int), t - np.floor(t)
    corners = np.array([(32, 9.7), (46.3, 24), (32, 38.3), (17.7, 24)])
    lasso = corners[side] + f[:, None] * (corners[(side + 1) % 4] - corners[side])
    x, y = _centres()
    expected = _seen(g, np.abs(x - 32) + np.abs(y - 24) < 14.3)
    faces = faces_in_polygon(mesh, CAMERA, caster, lasso, (64, 48))
    assert len(expected) > 20 and np.array_equal(faces, expected)
    assert np.array_equal(faces_in_polygon(mesh, CAMERA, caster, lasso[::-1], (64, 48)), faces)
    box = _rect(plane, (17.7, 9.7, 46.3, 38.3))
    assert len(box) > len(faces) + 10


def test_a_lasso_that_crosses_itself_holds_both_loops(plane):
    """A bow tie (its two diagonals cross at (32.2, 24), through no pixel centre): the faces
    seen in its left and right triangles, |y - 24| < |x - 32.2|, and none seen only in the
    top and bottom ones between them."""
    mesh, caster, g = plane
    bow = [(18.2, 10), (46.2, 38), (46.2, 10), (18.2, 38)]
    faces = faces_in_polygon(mesh, CAMERA, caster, bow, (64, 48))
    x, y = _centres()
    box = (x > 18.2) & (x < 46.2) & (y > 10) & (y < 38)
    loops = box & (np.abs(y - 24) < np.abs(x - 32.2))
    assert np.array_equal(faces, _seen(g, loops))
    only_between = set(_seen(g, box & ~loops)) - set(faces)
    assert len(only_between) > 10


def test_a_rectangle_traced_as_a_lasso_is_the_rectangle(plane):
    """One way of picking: 4096 points along a rectangle's edges give the rectangle's faces."""
    mesh, caster, _ = plane
    t = np.linspace(0.0, 1.0, 1024, endpoint=False)[:, None]
    corners = rect_polygon((12.2, 8.7, 50.1, 33.9))
    traced = np.concatenate([a + t * (b - a) for a, b in zip(corners, np.roll(corners, -1, 0),
                                                            strict=True)])
    assert traced.shape == (4096, 2)
    assert np.array_equal(faces_in_polygon(mesh, CAMERA, caster, traced, (64, 48)),
                          _rect(plane, (12.2, 8.7, 50.1, 33.9)))


@pytest.mark.parametrize(
    ("rect", "resolution", "message"),
    [
        ((0, 0, 65, 10), (64, 48), r"point 1 \(65, 0\) of the outline is not inside the 64 x 48"),
        ((-1, 0, 10, 10), (64, 48), "not inside the 64 x 48 image"),
        ((20, 10, 10, 20), (64, 48), "x0 < x1"),
        ((10, 10, 10, 20), (64, 48), "x0 < x1"),
        ((0, 0, 10), (64, 48), "4 finite numbers"),
        ((0, 0, 10, float("nan")), (64, 48), "4 finite numbers"),
        ((0, "a", 10, 10), (64, 48), "4 finite numbers"),
        ((10.1, 10.1, 10.4, 10.4), (64, 48), "holds no pixel centre"),
        ((0, 0, 10, 10), (64, 64), "aspect ratio 64:48"),
    ],
)
def test_a_bad_rectangle_or_resolution_is_refused_with_the_fix(plane, rect, resolution, message):
    with pytest.raises(ValueError, match=message):
        _rect(plane, rect, resolution)


@pytest.mark.parametrize(
    ("lasso", "message"),
    [
        ([(10, 10), (20, 20)], "3 or more points"),
        ([], "3 or more points"),
        ([(10, 10), (20, float("nan")), (30, 10)], "finite numbers"),
        ([(10, 10), (20, float("inf")), (30, 10)], "finite numbers"),
        ([(10, 10, 1), (20, 20, 1), (30, 10, 1)], r"points \(x, y\)"),
        ([(10, 10), "ab", (30, 10)], r"points \(x, y\)"),
        ("lasso", r"points \(x, y\)"),
        ([(10, 10), (20, 49), (30, 10)], r"point 1 \(20, 49\) of the outline is not inside"),
        ([(10, 10), (20, 20), (30, 30)], "holds no pixel centre"),  # all on one line
        ([(10.1, 10.1), (10.4, 10.1), (10.2, 10.4)], "draw a larger region"),
    ],
)
def test_a_bad_lasso_is_refused_with_the_fix(plane, lasso, message):
    mesh, caster, _ = plane
    with pytest.raises(ValueError, match=message):
        faces_in_polygon(mesh, CAMERA, caster, lasso, (64, 48))


def test_the_caster_must_be_of_the_mesh(plane):
    mesh, _, _ = plane
    with pytest.raises(ValueError, match="different mesh"):
        faces_in_polygon(mesh, CAMERA, RayCaster(grid_plane(n=2)), rect_polygon((0, 0, 10, 10)),
                         (64, 48))
