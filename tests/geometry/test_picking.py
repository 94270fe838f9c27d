"""Faces a view's camera sees inside a rectangle of its image (`stages.geometry.picking`)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stages.geometry.cameras import Camera
from stages.geometry.picking import faces_in_rect
from stages.geometry.raycast import RayCaster, render_gbuffer
from tests.geometry.render_meshes import grid_plane

# A 1 x 1 plane of 8 x 8 cells (128 faces) facing a 64 x 48 camera 2 units away: it covers
# about x 15-49, y 7-41 of the image; world +x is image right, world +y image up.
CAMERA = Camera((0.0, 0.0, 2.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), math.radians(40), 64, 48)


@pytest.fixture(scope="module")
def plane():
    mesh = grid_plane(n=8, size=1.0)
    return mesh, RayCaster(mesh)


def _projected(mesh, camera):
    """(F, 3, 2) pixel coordinates of every face's corners."""
    return camera.project(mesh.vertices).pixels[mesh.faces]


def test_a_rectangle_gives_the_faces_seen_at_its_pixels(plane):
    mesh, caster = plane
    rect = (5, 20, 40, 30)  # a wide, short band: columns 5-39, rows 20-29
    faces = faces_in_rect(mesh, CAMERA, caster, rect, (64, 48))
    g = render_gbuffer(mesh, CAMERA, caster)
    seen = np.unique(g.face_id[20:30, 5:40])
    assert faces.dtype == np.int64 and np.array_equal(faces, seen[seen >= 0])
    corners = _projected(mesh, CAMERA)
    assert faces.size and np.all(corners[faces, :, 0].min(axis=1) < 40)  # none right of it
    assert np.all(corners[faces, :, 1].min(axis=1) < 30)  # none below it
    assert np.all(corners[faces, :, 1].max(axis=1) > 20)  # none above it
    centre = corners.mean(axis=1)
    inside = (centre[:, 0] > 17) & (centre[:, 0] < 38) & (centre[:, 1] > 22) & (centre[:, 1] < 28)
    assert inside.sum() > 10 and set(np.flatnonzero(inside)) <= set(faces)


def test_the_whole_image_sees_every_face_and_a_corner_none(plane):
    mesh, caster = plane
    assert np.array_equal(faces_in_rect(mesh, CAMERA, caster, (0, 0, 64, 48), (64, 48)),
                          np.arange(len(mesh.faces)))
    assert faces_in_rect(mesh, CAMERA, caster, (0, 0, 6, 6), (64, 48)).size == 0  # background


def test_an_image_of_another_size_is_cast_at_its_own_pixels(plane):
    """Twice the camera's size: the rectangle is in that image's pixels, the same region."""
    mesh, caster = plane
    big = faces_in_rect(mesh, CAMERA, caster, (10, 20, 64, 60), (128, 96))
    g = render_gbuffer(mesh, Camera(CAMERA.position, CAMERA.look_at, CAMERA.up, CAMERA.fov_y,
                                    128, 96), caster)
    seen = np.unique(g.face_id[20:60, 10:64])
    assert np.array_equal(big, seen[seen >= 0])
    small = faces_in_rect(mesh, CAMERA, caster, (5, 10, 32, 30), (64, 48))
    assert len(set(big) ^ set(small)) < 0.2 * len(small)  # the same faces but for the edges


@pytest.mark.parametrize(
    ("rect", "resolution", "message"),
    [
        ((0, 0, 65, 10), (64, 48), "inside the 64 x 48 image"),
        ((-1, 0, 10, 10), (64, 48), "inside the 64 x 48 image"),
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
    mesh, caster = plane
    with pytest.raises(ValueError, match=message):
        faces_in_rect(mesh, CAMERA, caster, rect, resolution)


def test_the_caster_must_be_of_the_mesh(plane):
    mesh, _ = plane
    with pytest.raises(ValueError, match="different mesh"):
        faces_in_rect(mesh, CAMERA, RayCaster(grid_plane(n=2)), (0, 0, 10, 10), (64, 48))
