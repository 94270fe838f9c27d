"""UV rasterisation: coverage by UV area, exact texel centres, REPEAT wrapping, overlap policy,
and seam dilation."""

from __future__ import annotations

import numpy as np
import pytest

from stages.geometry.mesh import Mesh
from stages.geometry.uvraster import dilate, interpolate, rasterize_uv
from tests.geometry.render_meshes import load_shared, uv_sphere


def _triangle_mesh(uv_triangles: list[list[tuple[float, float]]]) -> Mesh:
    """One 3D triangle per UV triangle (positions arbitrary but non-degenerate)."""
    uv = np.array(uv_triangles, dtype=np.float64).reshape(-1, 2)
    vertices = np.c_[uv, np.zeros(len(uv))] + np.repeat(np.arange(len(uv_triangles)), 3)[:, None]
    return Mesh(vertices, np.arange(len(uv)).reshape(-1, 3), uv)


def _texel_centre_uv(size: int) -> np.ndarray:
    rows, cols = np.mgrid[0:size, 0:size]
    return np.stack([(cols + 0.5) / size, 1 - (rows + 0.5) / size], axis=-1)


def test_texel_counts_follow_uv_area(shared_meshes):
    mesh, _ = load_shared(shared_meshes, "fish")  # no overlapping charts
    size = 512
    raster = rasterize_uv(mesh, size)
    counts = np.bincount(raster.face_id[raster.mask], minlength=len(mesh.faces))
    expected = np.abs(mesh.uv_face_areas) * size * size
    assert abs(counts.sum() / expected.sum() - 1) < 0.005
    # per face: discretisation error shrinks with size (about perimeter / area)
    big = expected > 50
    assert big.sum() > 500
    ratio = counts[big] / expected[big]
    assert np.all(np.abs(ratio - 1) < 0.2)
    assert np.median(np.abs(ratio - 1)) < 0.03
    assert np.corrcoef(counts, expected)[0, 1] > 0.99


def test_sphere_atlas_is_covered_once():
    sphere = uv_sphere(16, 32)
    raster = rasterize_uv(sphere, 128)
    # the lat-long atlas fills [0, 1]^2 except the pole triangles' halves
    assert raster.mask.mean() == pytest.approx(1 - 1 / 16, abs=0.01)
    counts = np.bincount(raster.face_id[raster.mask], minlength=len(sphere.faces))
    expected = np.abs(sphere.uv_face_areas) * 128 * 128
    np.testing.assert_allclose(counts, expected, atol=0.6 * 128 / 16 + 1)


def test_barycentrics_reproduce_texel_centres():
    sphere = uv_sphere(8, 16)
    raster = rasterize_uv(sphere, 64)
    uv = interpolate(raster, sphere.uv)
    np.testing.assert_allclose(uv[raster.mask], _texel_centre_uv(64)[raster.mask], atol=1e-5)
    assert np.all(raster.bary[raster.mask] >= -1e-5)
    np.testing.assert_allclose(raster.bary.sum(axis=2)[raster.mask], 1.0, atol=1e-5)
    assert np.all(raster.face_id[~raster.mask] == -1) and np.all(raster.bary[~raster.mask] == 0)
    assert raster.face_id.dtype == np.int32 and raster.bary.dtype == np.float32
    # texel positions lie on the sphere's facets: within the chord sag of radius 0.5
    pos = interpolate(raster, sphere.vertices)[raster.mask]
    assert np.all(np.abs(np.linalg.norm(pos, axis=1) - 0.5) < 0.05)


def test_uvs_outside_the_unit_square_wrap():
    tri = [(0.1, 0.1), (0.4, 0.1), (0.1, 0.4)]
    inside = rasterize_uv(_triangle_mesh([tri]), 32)
    shifted = rasterize_uv(_triangle_mesh([[(u + 1.0, v - 2.0) for u, v in tri]]), 32)
    np.testing.assert_array_equal(inside.mask, shifted.mask)
    np.testing.assert_allclose(inside.bary, shifted.bary, atol=1e-5)
    # a face straddling u = 0 covers texels at both the left and the right edge
    straddle = rasterize_uv(_triangle_mesh([[(-0.2, 0.2), (0.2, 0.2), (0.0, 0.6)]]), 32)
    cols = np.nonzero(straddle.mask.any(axis=0))[0]
    assert cols.min() == 0 and cols.max() == 31 and not straddle.mask[:, 10:22].any()


def test_overlapping_faces_lowest_index_wins():
    tri = [(0.1, 0.1), (0.8, 0.1), (0.1, 0.8)]
    other = [(0.1, 0.1), (0.8, 0.1), (0.8, 0.8)]
    raster = rasterize_uv(_triangle_mesh([other, tri, tri]), 64)
    ids = raster.face_id[raster.mask]
    assert set(np.unique(ids)) == {0, 1}  # face 2 (same as 1) never wins
    alone = rasterize_uv(_triangle_mesh([tri]), 64).mask
    only_other = rasterize_uv(_triangle_mesh([other]), 64).mask
    np.testing.assert_array_equal(raster.face_id == 0, only_other)
    np.testing.assert_array_equal(raster.face_id == 1, alone & ~only_other)


def test_mirrored_and_degenerate_uv_faces():
    tri = [(0.05, 0.1), (0.45, 0.1), (0.05, 0.5)]
    mirrored = [(0.95, 0.1), (0.55, 0.1), (0.95, 0.5)]  # u -> 1 - u: negative UV area
    raster = rasterize_uv(_triangle_mesh([tri, mirrored, [(0.5, 0.9)] * 3]), 64)
    counts = np.bincount(raster.face_id[raster.mask], minlength=3)
    assert counts[0] == counts[1] > 0 and counts[2] == 0


def test_rasterize_errors():
    with pytest.raises(ValueError, match="positive integer"):
        rasterize_uv(uv_sphere(4, 8), 0)
    raster = rasterize_uv(uv_sphere(4, 8), 8)
    with pytest.raises(ValueError, match="one row per mesh vertex"):
        interpolate(raster, np.zeros((3, 3)))


def test_dilate_grows_known_texels_ring_by_ring():
    tex = np.zeros((9, 9, 3), dtype=np.float32)
    alpha = np.zeros((9, 9))
    tex[4, 4] = (0.2, 0.4, 0.6)
    alpha[4, 4] = 1
    one = dilate(tex, alpha, 1)
    np.testing.assert_array_equal(one.alpha, np.pad(np.ones((3, 3)), 3))
    np.testing.assert_allclose(
        one.texture[3:6, 3:6], np.broadcast_to((0.2, 0.4, 0.6), (3, 3, 3)), atol=1e-6
    )
    assert np.all(one.texture[one.alpha == 0] == 0)
    two = dilate(tex, alpha, 2)
    np.testing.assert_array_equal(two.alpha, np.pad(np.ones((5, 5)), 2))
    # a filled texel takes the mean of its known neighbours; known texels are kept exactly
    tex2 = np.zeros((5, 5), dtype=np.float32)
    a2 = np.zeros((5, 5))
    tex2[2, 1], tex2[2, 3] = 1.0, 3.0
    a2[2, 1] = a2[2, 3] = 1
    out = dilate(tex2, a2, 1)
    assert out.texture[2, 2] == pytest.approx(2.0)
    assert out.texture[2, 1] == 1.0 and out.texture[2, 3] == 3.0
    assert out.texture.shape == (5, 5)


def test_dilate_wraps_and_is_deterministic():
    tex = np.zeros((6, 6, 4), dtype=np.float32)
    alpha = np.zeros((6, 6))
    tex[0, 0] = 1.0
    alpha[0, 0] = 1
    out = dilate(tex, alpha, 1)
    assert out.alpha[5, 5] == 1 and out.alpha[0, 5] == 1 and out.alpha[5, 0] == 1
    np.testing.assert_array_equal(out.texture, dilate(tex, alpha, 1).texture)
    with pytest.raises(ValueError, match="alpha"):
        dilate(tex, np.zeros((5, 5)), 1)
