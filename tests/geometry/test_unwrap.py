"""xatlas in a child process: a valid atlas on a small mesh, and every way the child can fail
(segfault, non-zero exit, exception, timeout) becomes an UnwrapError instead of a crash."""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest
import trimesh

from stages.geometry.unwrap import UnwrapError, unwrap


# Child-process stand-ins for xatlas (module level, so the spawned child can import them).
def _segfault(vertices, faces, resolution, padding):
    os.kill(os.getpid(), signal.SIGSEGV)


def _exit_139(vertices, faces, resolution, padding):
    os._exit(139)


def _raise(vertices, faces, resolution, padding):
    raise ValueError("boom: non-manifold edge 12-13")


def _hang(vertices, faces, resolution, padding):
    time.sleep(60)


@pytest.fixture(scope="module")
def sphere() -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions=2)


def test_unwrap_gives_a_counter_clockwise_atlas_in_the_unit_square(sphere):
    atlas = unwrap(sphere.vertices, sphere.faces, mesh_name="icosphere")
    assert atlas.faces.shape == sphere.faces.shape
    assert np.array_equal(atlas.vertex_map[atlas.faces], sphere.faces)  # same faces, same order
    assert atlas.uv.shape == (len(atlas.vertex_map), 2)
    assert atlas.uv.min() >= 0.0 and atlas.uv.max() <= 1.0
    t = atlas.uv[atlas.faces]
    e1, e2 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    assert (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] > 0).all()
    assert atlas.charts >= 1 and len(atlas.vertex_map) > len(sphere.vertices)  # seams split


def test_a_segfaulting_child_becomes_an_unwrap_error(sphere):
    with pytest.raises(UnwrapError, match=r"xatlas crashed \(SIGSEGV\) while unwrapping ico"):
        unwrap(sphere.vertices, sphere.faces, mesh_name="ico", atlas_fn=_segfault)


def test_a_child_exiting_with_139_becomes_an_unwrap_error(sphere):
    expected = r"unwrapping process for ico \(320 faces\) exited with code 139: give the mesh"
    with pytest.raises(UnwrapError, match=expected):
        unwrap(sphere.vertices, sphere.faces, mesh_name="ico", atlas_fn=_exit_139)


def test_an_exception_in_the_child_is_reported_with_its_message(sphere):
    with pytest.raises(UnwrapError, match=r"xatlas failed on ico .*ValueError: boom: non-manif"):
        unwrap(sphere.vertices, sphere.faces, mesh_name="ico", atlas_fn=_raise)


def test_a_hanging_child_is_killed_at_the_time_limit(sphere):
    start = time.monotonic()
    with pytest.raises(UnwrapError, match=r"did not finish unwrapping ico .* within 2 s: raise"):
        unwrap(sphere.vertices, sphere.faces, mesh_name="ico", time_limit_s=2, atlas_fn=_hang)
    assert time.monotonic() - start < 15


def test_non_triangle_input_is_refused_before_starting_a_child():
    with pytest.raises(ValueError, match=r"faces \(F, 3\), got \(4, 3\) and \(2, 4\)"):
        unwrap(np.zeros((4, 3)), np.zeros((2, 4), int), mesh_name="quad")
