"""Mesh preparation: spot keeps its UVs bit for bit, penguin gets a valid atlas, bad input gives
clear errors, degenerate faces are dropped, and several materials / UDIM tiles share one
working atlas whose textures match the sources."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from stages.geometry.prepare import (
    MeshError,
    SourceMesh,
    SourcePart,
    prepare_mesh,
    uv_texel_counts,
)
from stages.io.mesh_files import load_mesh_file


def _square(offset=(0.0, 0.0), uv_offset=(0.0, 0.0), n=4):
    """An n x n grid of quads in z = 0 with uv = grid position in [0, 1]^2 (+ uv_offset)."""
    s = np.linspace(0.0, 1.0, n + 1)
    x, y = np.meshgrid(s, s, indexing="ij")
    vertices = np.stack([x.ravel() + offset[0], y.ravel() + offset[1], np.zeros(x.size)], 1)
    index = np.arange(x.size).reshape(n + 1, n + 1)
    a, b, c, d = index[:-1, :-1], index[1:, :-1], index[1:, 1:], index[:-1, 1:]
    faces = np.concatenate([np.stack([a, b, c], -1), np.stack([a, c, d], -1)]).reshape(-1, 3)
    uv = np.stack([x.ravel(), y.ravel()], 1) + uv_offset
    return vertices, faces, uv


def _texture(size: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).random((size, size, 3)).astype(np.float32)


@pytest.fixture(scope="module")
def spot(shared_meshes):
    path = shared_meshes / "spot" / "spot.obj"
    return trimesh.load(path, process=False), prepare_mesh(load_mesh_file(path))


def test_spot_keeps_its_uvs_bit_for_bit(spot):
    reference, prepared = spot
    assert prepared.mesh.uv.tobytes() == np.asarray(reference.visual.uv, np.float64).tobytes()
    assert np.array_equal(prepared.mesh.faces, reference.faces)  # same vertex order
    assert np.array_equal(prepared.parts[0].uv, reference.visual.uv)
    assert len(prepared.tiles) == 1 and prepared.tiles[0].scale == 1.0


def test_spot_report_states_the_uv_policy_findings(spot):
    _, prepared = spot
    report = prepared.report
    assert (report["faces"], report["vertices"], report["working_faces"]) == (5856, 3225, 5856)
    assert report["uv_charts"] == 13
    assert report["mirrored_faces"] == 181
    assert 0.001 < report["uv_overlap_fraction"] < 0.004  # small folds, about 0.2%
    assert report["uv_out_of_range_vertices"] > 0
    assert report["uv_range"][0][0] == pytest.approx(-0.052242)
    assert 0.4 < report["uv_coverage"] < 0.6
    assert report["degenerate_faces_dropped"] == 0 and report["unwrapped_parts"] == []
    problems = " ".join(report["problems"])
    assert "outside their tile's [0, 1]" in problems and "REPEAT" in problems
    assert "181 faces have mirrored UVs" in problems and "overlapping UV charts" in problems


def test_spot_is_normalised_and_the_transform_returns_to_the_users_placement(spot):
    reference, prepared = spot
    v = prepared.mesh.vertices
    assert (v.max(axis=0) - v.min(axis=0)).max() == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose((v.max(axis=0) + v.min(axis=0)) / 2, 0.0, atol=1e-12)
    back = v @ prepared.transform[:3, :3].T + prepared.transform[:3, 3]
    np.testing.assert_allclose(back, reference.vertices, atol=1e-12)
    assert prepared.texture.shape == (1024, 1024, 3) and prepared.texture.dtype == np.float32


def test_penguin_without_uvs_gets_a_valid_atlas(shared_meshes):
    path = shared_meshes / "penguin" / "penguin.obj"
    reference = trimesh.load(path, process=False)
    prepared = prepare_mesh(load_mesh_file(path))
    report = prepared.report
    assert report["unwrapped_parts"] == [0] and prepared.parts[0].unwrapped
    assert report["working_faces"] == len(reference.faces) == 6720
    assert report["uv_overlap_fraction"] == 0.0  # no overlapping charts
    assert report["mirrored_faces"] == 0 and report["zero_uv_area_faces"] == 0
    assert prepared.mesh.uv_face_areas.min() > 0  # every face mapped, positive UV area
    assert prepared.mesh.uv.min() >= 0.0 and prepared.mesh.uv.max() <= 1.0
    assert report["uv_charts"] > 1
    part = prepared.parts[0]  # the unwrapped mesh is the new original: same surface
    np.testing.assert_array_equal(part.vertices[part.faces], reference.vertices[reference.faces])
    assert "unwrapped with xatlas" in " ".join(report["problems"])


def test_bad_input_errors_name_the_mesh_and_the_fix():
    v, f, uv = _square()
    with pytest.raises(MeshError, match=r"empty.obj: the mesh is empty \(no vertices\): check"):
        prepare_mesh(SourceMesh("empty.obj", ()))
    with pytest.raises(MeshError, match=r"pts.ply: the mesh has 25 vertices but no faces: a point"):
        prepare_mesh(SourceMesh("pts.ply", (SourcePart("m", v, np.zeros((0, 3))),)))
    bad = v.copy()
    bad[7, 1] = np.nan
    expected = r"nan.obj: 1 vertices of part 'm' have NaN or infinite coordinates \(first: vertex 7"
    with pytest.raises(MeshError, match=expected):
        prepare_mesh(SourceMesh("nan.obj", (SourcePart("m", bad, f, uv),)))
    with pytest.raises(MeshError, match=r"faces indexing vertices 0\.\.99 but only 25 vertices"):
        prepare_mesh(SourceMesh("idx.obj", (SourcePart("m", v, np.array([[0, 1, 99]]), uv),)))
    with pytest.raises(ValueError, match=r"vertices must be \(V, 3\) and faces \(F, 3\) triangles"):
        SourcePart("m", v[:, :2], f)
    with pytest.raises(MeshError, match=r"all 3 vertices are at one point"):
        prepare_mesh(SourceMesh("dot.obj", (SourcePart("m", np.ones((3, 3)), [[0, 1, 2]]),)))


def test_degenerate_faces_are_dropped_from_the_working_mesh_only():
    v, f, uv = _square()
    extra = np.array([[0, 0, 1], [0, 1, 2]])  # a repeated corner, and collinear corners
    faces = np.concatenate([f[:5], extra, f[5:]])
    prepared = prepare_mesh(SourceMesh("deg.obj", (SourcePart("m", v, faces, uv),)))
    assert prepared.report["degenerate_faces_dropped"] == 2
    assert len(prepared.mesh.faces) == len(f) and len(prepared.parts[0].faces) == len(f) + 2
    assert prepared.source_face.tolist() == [*range(5), *range(7, len(f) + 2)]
    assert "2 degenerate faces" in prepared.report["problems"][0]


def test_duplicate_faces_and_non_manifold_edges_are_reported():
    v, f, uv = _square()
    clean = prepare_mesh(SourceMesh("clean.obj", (SourcePart("m", v, f, uv),))).report
    assert (clean["duplicate_faces"], clean["non_manifold_edges"]) == (0, 0)
    assert not any("corners" in p or "non-manifold" in p for p in clean["problems"])
    faces = np.concatenate([f, f[3:4]])  # one face twice: its three edges now have 3 faces
    report = prepare_mesh(SourceMesh("dup.obj", (SourcePart("m", v, faces, uv),))).report
    assert (report["duplicate_faces"], report["non_manifold_edges"]) == (1, 3)
    problems = " ".join(report["problems"])
    assert "1 faces repeat another face's three corners" in problems
    assert "3 edges are shared by more than two faces (non-manifold)" in problems


def test_materials_become_tiles_of_one_atlas_with_their_textures():
    red, blue = _texture(60, 1), _texture(60, 2)
    parts = (
        SourcePart("red", *_square(), base_color={1001: red}),
        SourcePart("blue", *_square(offset=(1.0, 0.0)), base_color={1001: blue}),
    )
    # 2 x 2 grid of 64-texel cells: 60-texel tiles with a 2-texel gutter, textures not resampled
    prepared = prepare_mesh(SourceMesh("two.obj", parts), atlas_size=128)
    assert [(t.material, t.udim) for t in prepared.tiles] == [("red", 1001), ("blue", 1001)]
    assert prepared.report["tiles"] == 2 and prepared.report["uv_overlap_fraction"] == 0.0
    assert prepared.tiles[0].offset == (2 / 128, 2 / 128) and prepared.tiles[0].scale == 60 / 128
    atlas = prepared.texture
    np.testing.assert_array_equal(atlas[128 - 62 : 128 - 2, 2:62], red)  # bottom-left cell
    np.testing.assert_array_equal(atlas[128 - 62 : 128 - 2, 66:126], blue)  # bottom-right cell
    for tile_index, part in enumerate(prepared.parts):
        working = prepared.mesh.uv[prepared.mesh.faces[prepared.source_part == tile_index]]
        expected = prepared.tiles[tile_index].to_working(part.uv[part.faces])
        np.testing.assert_allclose(working, expected)
        assert (prepared.face_tile[prepared.source_part == tile_index] == tile_index).all()


def test_untextured_udim_layout_is_detected_and_straddling_uvs_are_not():
    v, f, uv = _square()
    v2, _, _ = _square(offset=(0.0, 2.0))
    faces = np.concatenate([f, f + len(v)])
    udim = SourcePart(
        "body", np.concatenate([v, v2]), faces, np.concatenate([uv, uv + np.array([1, 0])])
    )
    prepared = prepare_mesh(SourceMesh("udim.obj", (udim,)), atlas_size=256)
    assert [t.udim for t in prepared.tiles] == [1001, 1002] and prepared.tiles[0].udim_set
    assert prepared.report["uv_out_of_range_vertices"] == 0
    straddling = SourcePart("body", v, f, uv * 1.5)  # faces cross u = 1: REPEAT, one tile
    prepared = prepare_mesh(SourceMesh("repeat.obj", (straddling,)))
    assert len(prepared.tiles) == 1 and not prepared.tiles[0].udim_set
    assert prepared.report["uv_out_of_range_vertices"] > 0


def test_z_up_files_are_rotated_to_y_up():
    v, f, uv = _square()
    standing = v[:, [0, 2, 1]]  # the square stands in the x-z plane: its height is along z
    part = SourcePart("m", standing, f[:, ::-1], uv)
    prepared = prepare_mesh(SourceMesh("z.usda", (part,), up_axis="Z"))
    extent = np.ptp(prepared.mesh.vertices, axis=0)
    np.testing.assert_allclose(extent, [1.0, 1.0, 0.0], atol=1e-12)  # height now along +Y
    back = prepared.mesh.vertices @ prepared.transform[:3, :3].T + prepared.transform[:3, 3]
    np.testing.assert_allclose(back, standing, atol=1e-12)


def test_a_normal_map_reaches_the_working_mesh():
    flat = np.zeros((8, 8, 3), np.float32)
    flat[..., 2] = 1.0
    part = SourcePart("m", *_square(), base_color={1001: _texture(8, 0)}, normal_map={1001: flat})
    prepared = prepare_mesh(SourceMesh("n.obj", (part,)))
    assert np.array_equal(prepared.mesh.normal_map, flat) and prepared.tiles[0].has_normal_map


def test_texel_counts_see_overlap_but_not_shared_edges():
    uv = np.array([[0.1, 0.1], [0.9, 0.1], [0.9, 0.9], [0.1, 0.9]])
    quad = np.array([[0, 1, 2], [0, 2, 3]])
    counts, _ = uv_texel_counts(uv, quad, 64)
    assert counts.max() == 1 and counts.sum() == pytest.approx(0.64 * 64**2, rel=0.05)
    mirrored_copy = np.array([[0, 1, 2], [2, 1, 0]])
    counts, _ = uv_texel_counts(uv, mirrored_copy, 64)
    assert counts.max() == 2 and (counts == 1).sum() == 0
    wrapped, _ = uv_texel_counts(uv + 3.0, quad, 64)  # REPEAT: same texels
    assert np.array_equal(wrapped, uv_texel_counts(uv, quad, 64)[0])
