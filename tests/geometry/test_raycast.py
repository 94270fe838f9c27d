"""Geometry buffers (R_g), local cameras and texture-mapped renders (R_mat)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from stages.geometry.cameras import Camera
from stages.geometry.mesh import Mesh
from stages.geometry.patches import vertex_values
from stages.geometry.raycast import RayCaster, render_gbuffer, render_gbuffers
from stages.geometry.sampling import (
    face_sampling_weights,
    sample_local_cameras,
    visible_pixel_counts,
)
from stages.geometry.texture import (
    render_material,
    render_materials,
    sample_image,
    sample_texture,
)
from tests.geometry.render_meshes import grid_plane, load_shared, uv_sphere


@pytest.fixture(scope="module")
def fine_sphere() -> Mesh:
    """Icosphere fine enough that area-weighted vertex normals are radial to < 1e-3."""
    ico = trimesh.creation.icosphere(subdivisions=7, radius=0.5)
    return Mesh(ico.vertices, ico.faces, np.zeros((len(ico.vertices), 2)))


@pytest.fixture(scope="module")
def plane() -> Mesh:
    return grid_plane(n=4, size=1.0)


def _random_unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def test_sphere_centre_pixel_normal_faces_the_camera(fine_sphere):
    rng = np.random.default_rng(0)
    caster = RayCaster(fine_sphere)
    for _ in range(12):
        direction = _random_unit(rng)
        up = np.cross(direction, _random_unit(rng))
        cam = Camera(
            tuple(direction * rng.uniform(1.2, 3.0)),
            (0, 0, 0),
            tuple(up),
            rng.uniform(0.3, 1.0),
            33,
            33,
        )
        gb = render_gbuffer(fine_sphere, cam, caster)
        assert gb.centre_covered and gb.anchor == (16, 16)
        np.testing.assert_allclose(gb.normal_cam[16, 16], [0, 0, 1], atol=1e-3)
        np.testing.assert_allclose(gb.normal_world[16, 16], -cam.forward, atol=1e-3)
        # all visible normals face the camera and are unit length
        n = gb.normal_cam[gb.mask]
        np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
        assert np.all(n[:, 2] > 0)


def test_plane_buffers_are_exact(plane):
    cam = Camera((0.05, -0.05, 2.0), (0.05, -0.05, 0.0), (0, 1, 0), 0.35, 48, 40)
    gb = render_gbuffer(plane, cam, RayCaster(plane))
    assert gb.mask.all()
    # z-depth (not ray length) is constant on a plane facing the camera
    np.testing.assert_allclose(gb.depth, 2.0, atol=1e-5)
    rows, cols = np.mgrid[0:40, 0:48]
    centres = np.stack([cols + 0.5, rows + 0.5], -1).reshape(-1, 2)
    expected = cam.unproject(centres, np.full(len(centres), 2.0)).reshape(40, 48, 3)
    np.testing.assert_allclose(gb.position, expected, atol=1e-5)
    np.testing.assert_allclose(gb.uv, expected[..., :2] + 0.5, atol=1e-5)
    np.testing.assert_allclose(gb.normal_cam, np.broadcast_to([0, 0, 1], (40, 48, 3)), atol=1e-6)
    # barycentrics reconstruct the position in the face that was hit
    corners = plane.vertices[plane.faces[gb.face_id]]
    np.testing.assert_allclose(np.einsum("hwk,hwkc->hwc", gb.bary, corners), gb.position, atol=1e-5)
    np.testing.assert_allclose(gb.bary.sum(axis=2), 1.0, atol=1e-6)
    # relative positions: camera frame = world frame here, origin at the centre pixel
    assert gb.anchor == (20, 24)
    np.testing.assert_allclose(gb.rel_position, expected - expected[20, 24], atol=1e-5)
    for name in ("bary", "depth", "position", "normal_world", "normal_cam", "rel_position", "uv"):
        assert getattr(gb, name).dtype == np.float32, name
    assert gb.face_id.dtype == np.int32 and gb.mask.dtype == bool


def test_background_and_moved_anchor(plane):
    caster = RayCaster(plane)
    # The plane fills only the right part of the view: the centre pixel misses.
    cam = Camera((-0.9, 0.0, 1.0), (-0.9, 0.0, 0.0), (0, 1, 0), 1.2, 31, 31)
    gb = render_gbuffer(plane, cam, caster)
    assert not gb.mask[15, 15] and gb.mask.any() and not gb.mask.all()
    assert not gb.centre_covered
    r, c = gb.anchor
    assert gb.mask[r, c] and r == 15 and c > 15
    assert not gb.mask[15, 15:c].any()  # nearest covered pixel along the centre row
    np.testing.assert_array_equal(gb.rel_position[r, c], 0.0)
    bg = ~gb.mask
    assert np.all(gb.face_id[bg] == -1) and np.all(np.isinf(gb.depth[bg]))
    for name in ("bary", "position", "normal_world", "normal_cam", "rel_position", "uv"):
        assert np.all(getattr(gb, name)[bg] == 0), name
    # looking away: nothing is covered
    away = Camera((0, 0, 1.0), (0, 0, 2.0), (0, 1, 0), 0.5, 9, 9)
    empty = render_gbuffer(plane, away, caster)
    assert not empty.mask.any() and empty.anchor == (-1, -1) and not empty.centre_covered
    assert np.all(empty.rel_position == 0)


def test_supersampling_keeps_centre_samples_and_averages_images():
    sphere = uv_sphere(24, 48)
    caster = RayCaster(sphere)
    cam = Camera((0.0, 0.3, 1.6), (0, 0, 0), (0, 1, 0), 0.8, 40, 40)
    plain = render_gbuffer(sphere, cam, caster)
    ss = render_gbuffer(sphere, cam, caster, supersample=3)
    np.testing.assert_array_equal(ss.mask, plain.mask)
    np.testing.assert_allclose(ss.depth[plain.mask], plain.depth[plain.mask], atol=1e-4)
    assert ss.uv_samples.shape == (40, 40, 9, 2) and ss.sample_mask.shape == (40, 40, 9)
    cover = ss.coverage
    assert cover[20, 20] == 1.0 and cover[0, 0] == 0.0
    edge = (cover > 0) & (cover < 1)
    assert edge.sum() > 40  # the silhouette is anti-aliased
    # averaged normals stay unit length, and match the plain render in the interior
    n = ss.normal_cam[cover > 0]
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
    inner = cover == 1
    assert np.abs(ss.normal_cam[inner] - plain.normal_cam[inner]).max() < 0.05
    np.testing.assert_array_equal(plain.coverage, plain.mask.astype(np.float32))
    with pytest.raises(ValueError, match="odd integer"):
        render_gbuffer(sphere, cam, caster, supersample=2)


def test_caster_must_match_the_mesh(plane):
    other = grid_plane(n=2)
    cam = Camera((0, 0, 2), (0, 0, 0), (0, 1, 0), 0.5, 8, 8)
    with pytest.raises(ValueError, match="built for a different mesh"):
        render_gbuffer(plane, cam, RayCaster(other))


def test_threaded_ray_queries_equal_one_thread(fine_sphere):
    cam = Camera((0.3, 0.4, 1.6), (0, 0, 0), (0, 1, 0), 0.9, 200, 180)  # 36k rays: 4 parts
    one, four = RayCaster(fine_sphere, threads=1), RayCaster(fine_sphere, threads=4)
    rays = cam.rays()
    o, d = rays.origins.reshape(-1, 3), rays.directions.reshape(-1, 3)
    a, b = one.intersect(o, d), four.intersect(o, d)
    assert set(a) == set(b) and all(np.array_equal(a[k], b[k]) for k in a)
    assert (a["primID"] >= 0).mean() > 0.2
    for s in (1, 3):  # 3 and 20 bands of rays, cast and shaded one band per thread by four
        ga, gb = render_gbuffer(fine_sphere, cam, one, s), render_gbuffer(fine_sphere, cam, four, s)
        assert all(np.array_equal(x, y) for x, y in zip(ga, gb, strict=True))
        assert not ga.mask.all() and (ga.rel_position[ga.coverage == 0] == 0).all()
    with pytest.raises(ValueError, match="threads must be at least 1"):
        RayCaster(fine_sphere, threads=0)


@pytest.mark.parametrize("size, supersample", [(32, 1), (12, 3), (130, 1)])
def test_cameras_rendered_together_equal_one_at_a_time(fine_sphere, size, supersample):
    """Bands of whole small cameras (32 px: 16 per cast, threaded), of rows for a large one
    (130 px), supersampled: every field of every buffer bit for bit, misses and moved anchors
    included."""
    rng = np.random.default_rng(size)
    cams = []
    for i in range(40 if size < 100 else 3):
        d = _random_unit(rng)
        target = rng.normal(size=3) * (0.6 if i % 3 == 0 else 0.05)  # some look past the edge
        cams.append(Camera(tuple(d * rng.uniform(0.7, 2.5)), tuple(target), (0, 1, 0) if
                           abs(d[1]) < 0.9 else (1, 0, 0), float(rng.uniform(0.3, 1.2)), size,
                           size))
    caster = RayCaster(fine_sphere)
    together = render_gbuffers(fine_sphere, cams, caster, supersample)
    assert len(together) == len(cams)
    for cam, g in zip(cams, together, strict=True):
        alone = render_gbuffer(fine_sphere, cam, caster, supersample)
        assert g.anchor == alone.anchor and g.centre_covered == alone.centre_covered
        for name, a, b in zip(g._fields, g, alone, strict=True):
            if isinstance(a, np.ndarray):
                assert a.shape == b.shape and np.array_equal(a, b), name
    assert any(g.mask.any() for g in together) and any(not g.mask.all() for g in together)
    if size < 100:  # 40 cameras: some miss the centre and move their anchor
        assert any(g.mask.any() and not g.centre_covered for g in together)
    with pytest.raises(ValueError, match="must be of one size"):
        render_gbuffers(fine_sphere, [cams[0], Camera((0, 0, 2), (0, 0, 0), (0, 1, 0), 0.5, 8,
                                                       8)], caster)
    assert render_gbuffers(fine_sphere, [], caster) == []


def _check_local_cameras(mesh: Mesh, rng: np.random.Generator, n: int) -> float:
    """Render each local camera; return the fraction whose centre pixel hits the sampled point
    (asserting position and depth there)."""
    caster = RayCaster(mesh)
    local = sample_local_cameras(
        mesh,
        mesh.face_areas,
        n,
        rng,
        distance_range=(0.2, 0.3),
        fov_range=(0.4, 0.8),
        resolution=33,
    )
    assert local.faces.shape == (n,) and local.points.shape == (n, 3)
    hits = 0
    for i, cam in enumerate(local.cameras):
        assert 0.2 <= local.distances[i] <= 0.3 and 0.4 <= cam.fov_y <= 0.8
        np.testing.assert_allclose(cam.look_at, local.points[i])
        np.testing.assert_allclose(
            np.linalg.norm(np.subtract(cam.position, cam.look_at)), local.distances[i]
        )
        # the camera's up is v - p for a corner v of the face (projected off the axis)
        up_cam = cam.rotation @ (mesh.vertices[mesh.faces[local.faces[i]]] - local.points[i]).T
        assert np.any(np.isclose(np.arctan2(up_cam[0], up_cam[1]), 0.0, atol=1e-6))
        gb = render_gbuffer(mesh, cam, caster)
        if gb.face_id[16, 16] != local.faces[i]:
            continue  # occluded (concave region): allowed, counted
        hits += 1
        np.testing.assert_allclose(gb.position[16, 16], local.points[i], atol=1e-5)
        np.testing.assert_allclose(gb.depth[16, 16], local.distances[i], atol=1e-5)
        np.testing.assert_allclose(gb.bary[16, 16], local.bary[i], atol=1e-4)
    return hits / n


def test_local_cameras_look_at_their_point_from_their_distance():
    assert _check_local_cameras(uv_sphere(24, 48), np.random.default_rng(7), 20) == 1.0


def test_local_cameras_on_spot(shared_meshes):
    mesh, _ = load_shared(shared_meshes, "spot")
    assert _check_local_cameras(mesh, np.random.default_rng(8), 30) >= 0.9


def test_local_cameras_follow_the_weights():
    sphere = uv_sphere(12, 24)
    weights = np.zeros(len(sphere.faces))
    weights[[5, 40]] = [1.0, 3.0]
    local = sample_local_cameras(sphere, weights, 400, np.random.default_rng(9))
    assert set(np.unique(local.faces)) == {5, 40}
    assert abs(np.mean(local.faces == 40) - 0.75) < 0.07
    np.testing.assert_allclose(local.bary.sum(axis=1), 1.0)
    assert np.all(local.bary >= 0)
    with pytest.raises(ValueError, match="not all zero"):
        sample_local_cameras(sphere, np.zeros(len(sphere.faces)), 3, np.random.default_rng(0))
    with pytest.raises(ValueError, match=r"weights must be \(F,\)"):
        sample_local_cameras(sphere, np.ones(3), 3, np.random.default_rng(0))


def test_weights_from_a_view_cover_only_visible_faces():
    sphere = uv_sphere(24, 48)
    cam = Camera((0, 0, 2.0), (0, 0, 0), (0, 1, 0), 0.7, 64, 64)
    gb = render_gbuffer(sphere, cam, RayCaster(sphere))
    counts = visible_pixel_counts(gb.face_id, len(sphere.faces))
    weights = face_sampling_weights(sphere.face_areas, counts)
    local = sample_local_cameras(sphere, weights, 50, np.random.default_rng(10))
    assert np.all(local.points[:, 2] > 0)  # all on the visible (+Z) hemisphere


def test_render_material_maps_textures_at_the_buffer_uvs(plane):
    rng = np.random.default_rng(11)
    albedo = rng.random((16, 16, 3)).astype(np.float32)
    alpha = (rng.random((8, 8)) > 0.5).astype(np.float32)
    material = rng.random((32, 32, 2)).astype(np.float32)
    cam = Camera((0.0, 0.0, 1.0), (0, 0, 0), (0, 1, 0), 1.4, 24, 24)
    gb = render_gbuffer(plane, cam, RayCaster(plane))
    out = render_material(gb, albedo, alpha, material)
    m = gb.mask
    assert 0 < m.sum() < m.size
    np.testing.assert_allclose(out.albedo[m], sample_texture(albedo, gb.uv[m]), atol=1e-6)
    np.testing.assert_allclose(out.alpha[m], sample_texture(alpha, gb.uv[m]), atol=1e-6)
    np.testing.assert_allclose(out.material[m], sample_texture(material, gb.uv[m]), atol=1e-6)
    assert np.all(out.albedo[~m] == 0) and np.all(out.alpha[~m] == 0)
    assert out.material.shape == (24, 24, 2)
    plain = render_material(gb, albedo)
    np.testing.assert_array_equal(plain.alpha, m.astype(np.float32))
    assert plain.material is None
    with pytest.raises(ValueError, match=r"albedo must be \(T, T, 3\)"):
        render_material(gb, albedo[..., :2])


@pytest.mark.parametrize("supersample", [1, 3])
def test_materials_of_many_buffers_equal_one_at_a_time(supersample):
    """One lookup per texture for many buffers gives each buffer's `render_material` bit for
    bit (albedo, alpha, material; misses included), and the features interpolated over many
    buffers each one's."""
    sphere = uv_sphere(24, 48)
    rng = np.random.default_rng(supersample)
    caster = RayCaster(sphere)
    cams = [Camera(tuple(_random_unit(rng) * rng.uniform(0.7, 2.0)), (0, 0, 0), (0, 1, 0),
                   float(rng.uniform(0.4, 1.0)), 20, 20) for _ in range(12)]
    buffers = render_gbuffers(sphere, cams, caster, supersample)
    albedo = rng.random((16, 16, 3)).astype(np.float32)
    alpha = rng.random((8, 8)).astype(np.float32)
    material = rng.random((32, 32, 2)).astype(np.float32)
    for textures in ((albedo,), (albedo, alpha, material)):
        together = render_materials(buffers, *textures)
        for g, images in zip(buffers, together, strict=True):
            alone = render_material(g, *textures)
            for a, b in zip(images, alone, strict=True):
                assert (a is None and b is None) or np.array_equal(a, b)
    assert render_materials([], albedo) == []
    features = rng.random((len(sphere.vertices), 5)).astype(np.float32)
    many = vertex_values(buffers, sphere.faces, features)
    assert many.shape == (12, 20, 20, 5)
    for g, values in zip(buffers, many, strict=True):
        assert np.array_equal(values, vertex_values([g], sphere.faces, features)[0])
        assert np.all(values[~g.mask] == 0) and np.any(values[g.mask] != 0)
    other = render_gbuffer(sphere, cams[0], caster, 5)
    with pytest.raises(ValueError, match="share one supersampling"):
        render_materials([buffers[0], other], albedo)


def test_far_lookups_wrap_or_clamp_and_leave_the_others_as_they_are():
    """Coordinates beyond 2^20 texels are brought near the image first (remap's integer
    conversion would overflow): a far UV reads the texel its wrap names, a far pixel the edge,
    and the other lookups of the same call are exactly what they are alone."""
    rng = np.random.default_rng(3)
    tex = rng.random((8, 8, 3)).astype(np.float32)
    near = rng.random((50, 2)).astype(np.float32)
    far = np.array([[0.25 + 2.0**18, 0.375], [0.625, 0.125 - 2.0**18]], dtype=np.float32)
    mixed = sample_texture(tex, np.concatenate([near, far]))
    assert np.array_equal(mixed[:50], sample_texture(tex, near))
    np.testing.assert_allclose(mixed[50:], sample_texture(tex, [[0.25, 0.375], [0.625, 0.125]]),
                               atol=1e-6)
    pixels = np.array([[3.5, 2.5], [1e9, 4.5], [-1e9, 6.5]], dtype=np.float32)
    got = sample_image(tex, pixels)
    assert np.array_equal(got[0], sample_image(tex, pixels[:1])[0])
    np.testing.assert_allclose(got[1:], tex[[4, 6], [7, 0]], atol=1e-6)  # the edge columns


def test_render_material_supersampled_averages_subsamples():
    sphere = uv_sphere(24, 48)
    cam = Camera((0, 0, 1.8), (0, 0, 0), (0, 1, 0), 0.8, 20, 20)
    gb = render_gbuffer(sphere, cam, RayCaster(sphere), supersample=3)
    # a texture with one value per half: averaged pixels near u = 0.5 mix the two
    tex = np.zeros((4, 64, 3), dtype=np.float32)
    tex[:, 32:] = 1.0
    out = render_material(gb, tex)
    ref = np.zeros(gb.sample_mask.shape)
    inside = gb.sample_mask
    ref[inside] = sample_texture(tex, gb.uv_samples[inside])[:, 0]
    expected = ref.sum(axis=2) / np.maximum(inside.sum(axis=2), 1)
    np.testing.assert_allclose(out.albedo[..., 0][gb.mask], expected[gb.mask], atol=1e-5)
    assert np.any((out.albedo[..., 0] > 0.05) & (out.albedo[..., 0] < 0.95))


def test_plane_seen_from_behind_keeps_its_normal(plane):
    cam = Camera((0, 0, -2.0), (0, 0, 0), (0, 1, 0), 0.4, 9, 9)
    gb = render_gbuffer(plane, cam, RayCaster(plane))
    assert gb.mask.all()
    np.testing.assert_allclose(gb.normal_world[4, 4], [0, 0, 1], atol=1e-6)
    np.testing.assert_allclose(gb.normal_cam[4, 4], [0, 0, -1], atol=1e-6)
    assert math.isclose(float(gb.depth[4, 4]), 2.0, abs_tol=1e-5)
