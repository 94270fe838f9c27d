"""Procedural shapes: closed, consistently wound, analytic UVs that are valid charts, seeded and
bit-for-bit deterministic, fast at the smoke DAG's size."""

from __future__ import annotations

import time

import numpy as np
import pytest
import trimesh

from stages.geometry.mesh import Mesh
from stages.geometry.prepare import count_uv_charts, uv_texel_counts
from stages.geometry.shapes import SHAPES, ShapeMesh

CHARTS = {"bumpy_sphere": 6, "urchin": 6, "creased_torus": 2, "scaled_cylinder": 3}


@pytest.fixture(scope="module", params=sorted(SHAPES))
def shape(request) -> tuple[str, ShapeMesh]:
    return request.param, SHAPES[request.param](np.random.default_rng(3), 12)


def test_shape_is_a_closed_outward_surface(shape):
    _, mesh = shape
    welded = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    welded.merge_vertices()  # seam copies share positions exactly, so this closes the surface
    assert welded.is_watertight and welded.is_winding_consistent
    assert welded.volume > 0  # faces counter-clockwise seen from outside
    assert Mesh(*mesh).face_areas.min() > 0


def test_shape_uvs_are_counter_clockwise_non_overlapping_charts(shape):
    name, mesh = shape
    assert mesh.uv.min() >= 0.0 and mesh.uv.max() <= 1.0
    assert Mesh(*mesh).uv_face_areas.min() > 0
    assert count_uv_charts(mesh.faces, len(mesh.vertices)) == CHARTS[name]
    counts, spanning = uv_texel_counts(mesh.uv, mesh.faces, 256)
    assert spanning == 0 and counts.max() == 1  # no texel covered twice


def test_same_seed_same_bits_other_seed_other_shape():
    for make in SHAPES.values():
        a, b = make(np.random.default_rng(5)), make(np.random.default_rng(5))
        c = make(np.random.default_rng(6))
        assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
        assert np.array_equal(a.faces, c.faces) and not np.array_equal(a.vertices, c.vertices)


def test_resolution_sets_the_face_count_and_the_default_is_smoke_sized():
    assert len(SHAPES["urchin"](np.random.default_rng(0), 8).faces) == 12 * 8**2
    for make in SHAPES.values():
        start = time.perf_counter()
        mesh = make(np.random.default_rng(0))
        assert time.perf_counter() - start < 2.0
        assert 2000 <= len(mesh.faces) <= 4000


def test_urchin_spines_stand_out_of_the_sphere():
    mesh = SHAPES["urchin"](np.random.default_rng(0), 24, spines=48, length=0.4)
    radius = np.linalg.norm(mesh.vertices, axis=1)
    assert radius.min() == pytest.approx(1.0, abs=1e-9)  # bare sphere between spines
    assert 1.25 < radius.max() <= 1.4 + 1e-9
