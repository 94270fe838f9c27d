"""Per-vertex surface features: ranges, seam consistency, determinism, and that each feature
measures what it says on shapes with known geometry."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from stages.geometry.mesh import Mesh
from stages.views.features import FEATURE_NAMES, surface_features


@pytest.fixture(scope="module")
def fish_features(fish):
    return surface_features(fish, np.random.default_rng(0))


def test_shapes_dtypes_and_documented_ranges(fish, fish_features):
    f = fish_features
    v = len(fish.vertices)
    assert f.convexity.shape == (v, 2) and f.occlusion.shape == (v,)
    assert f.as_matrix().shape == (v, len(FEATURE_NAMES)) and f.as_matrix().dtype == np.float32
    assert np.all(np.abs(f.convexity) < 1.0)
    for values in (f.occlusion, f.up_facing, f.height):
        assert values.min() >= 0.0 and values.max() <= 1.0
    assert f.height.min() == 0.0 and f.height.max() == 1.0
    np.testing.assert_allclose(f.up_facing, (fish.vertex_normals[:, 1] + 1) / 2, atol=1e-6)
    # Centred per mesh: about as much convex as concave surface.
    assert abs(np.median(f.convexity[:, 0])) < 0.05


def test_seam_copies_get_identical_rows(fish, fish_features):
    _, inverse, counts = np.unique(fish.vertices, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    seam = np.flatnonzero(counts[inverse] > 1)
    assert len(seam) > 200  # the fish has 211 extra seam vertices
    rows = fish_features.as_matrix()
    first = {}
    for i in seam:
        j = first.setdefault(inverse[i], i)
        np.testing.assert_array_equal(rows[i], rows[j])


def test_same_generator_seed_gives_identical_features(fish, fish_features):
    again = surface_features(fish, np.random.default_rng(0))
    np.testing.assert_array_equal(again.as_matrix(), fish_features.as_matrix())
    other = surface_features(fish, np.random.default_rng(1))
    np.testing.assert_array_equal(other.convexity, fish_features.convexity)
    # Other ray directions: occlusion changes a little, not in substance.
    assert 0 < np.abs(other.occlusion - fish_features.occlusion).mean() < 0.03


def test_convexity_and_occlusion_follow_bumps(bumpy_sphere):
    u = bumpy_sphere.vertices / np.linalg.norm(bumpy_sphere.vertices, axis=1, keepdims=True)
    bump = np.sin(8 * np.arctan2(u[:, 2], u[:, 0])) * np.cos(4 * np.arcsin(u[:, 1]))
    f = surface_features(bumpy_sphere, np.random.default_rng(0))
    for scale in range(2):
        assert np.corrcoef(bump, f.convexity[:, scale])[0, 1] > 0.9
    tops, valleys = bump > 0.7, bump < -0.7
    assert f.convexity[tops, 0].mean() > 0.5 and f.convexity[valleys, 0].mean() < -0.5
    assert f.occlusion[valleys].mean() > 0.05 > f.occlusion[tops].mean()


def test_featureless_sphere_stays_near_zero_convexity_and_open():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.4)
    f = surface_features(
        Mesh(sphere.vertices, sphere.faces, np.zeros((len(sphere.vertices), 2))),
        np.random.default_rng(0),
    )
    assert np.abs(f.convexity).mean() < 0.2
    assert f.occlusion.max() == 0.0


def test_bad_inputs_are_refused(fish):
    with pytest.raises(ValueError, match="n_directions must be >= 1, got 0"):
        surface_features(fish, np.random.default_rng(0), n_directions=0)
    empty = Mesh(np.zeros((3, 3)), np.zeros((0, 3), dtype=np.int64), np.zeros((3, 2)))
    with pytest.raises(ValueError, match="mesh has no faces"):
        surface_features(empty, np.random.default_rng(0))
