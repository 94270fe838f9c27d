"""Reference brushes: each source builds a valid library, the artifact round-trips, bad input
fails clearly."""

from __future__ import annotations

import numpy as np
import pytest

from stages.apps.brush import (
    Brush,
    MaterialMaps,
    PatchSampling,
    brush_from_material,
    brush_from_mesh,
    brush_from_view,
    load_brush,
    pack_material,
    read_material_folder,
    save_brush,
)
from stages.io.images import write_png

SAMPLING = PatchSampling(count=12, resolution=16)


def _check_library(brush: Brush, count: int = 12, size: int = 16) -> None:
    assert brush.count == count and brush.resolution == size
    assert brush.albedo.shape == (count, size, size, 3)
    assert np.all(brush.known <= brush.coverage)
    covered = brush.coverage > 0
    np.testing.assert_allclose(np.linalg.norm(brush.normals[covered], axis=1), 1.0, atol=1e-4)
    assert np.all(brush.coverage.mean(axis=(1, 2)) >= SAMPLING.min_coverage)
    assert brush.albedo.min() >= 0.0 and brush.albedo.max() <= 1.0
    # the surface features of the source mesh, 0 off it
    assert brush.features.shape == (count, size, size, 5)
    assert np.abs(brush.features).max() <= 1.0 + 1e-5  # interpolated: float rounding only
    assert (brush.features[~covered] == 0).all()


def test_a_view_brush_samples_mostly_known_patches(ball):
    v = ball.view
    brush = brush_from_view(
        ball.mesh,
        ball.caster,
        v.texture,
        v.alpha,
        v.face_weights,
        v.image,
        np.random.default_rng(0),
        SAMPLING,
    )
    _check_library(brush)
    known = brush.known.sum(axis=(1, 2)) / brush.coverage.sum(axis=(1, 2))
    assert known.min() >= 0.9 and brush.source == "view" and brush.material is None


def test_a_user_guided_view_brush_stays_on_the_selected_faces(ball):
    v = ball.view
    faces = np.flatnonzero(v.face_weights > np.quantile(v.face_weights[v.face_weights > 0], 0.5))
    brush = brush_from_view(
        ball.mesh,
        ball.caster,
        v.texture,
        v.alpha,
        v.face_weights,
        v.image,
        np.random.default_rng(0),
        SAMPLING,
        faces=faces,
    )
    _check_library(brush)
    assert brush.info["faces"] == len(faces)
    with pytest.raises(
        ValueError,
        match=r"faces out of range: \[1200\] \(the mesh has faces "
        r"0..1199\)",
    ):
        brush_from_view(
            ball.mesh,
            ball.caster,
            v.texture,
            v.alpha,
            v.face_weights,
            v.image,
            np.random.default_rng(0),
            SAMPLING,
            faces=[3, 1200],
        )
    unseen = np.flatnonzero(v.face_weights == 0)[:5]
    with pytest.raises(ValueError, match="none of the 5 selected faces is seen by the view"):
        brush_from_view(
            ball.mesh,
            ball.caster,
            v.texture,
            v.alpha,
            v.face_weights,
            v.image,
            np.random.default_rng(0),
            SAMPLING,
            faces=unseen,
        )


def test_a_material_brush_carries_the_normal_map_and_packed_channels():
    rng = np.random.default_rng(1)
    albedo = rng.random((32, 32, 3)).astype(np.float32)
    tilted = np.zeros((32, 32, 3), np.float32)
    tilted[..., 0], tilted[..., 2] = 0.6, 0.8  # every normal tilted towards +u (= +X)
    roughness = np.full((32, 32), 0.7, np.float32)
    brush = brush_from_material(MaterialMaps(albedo, tilted, roughness), rng, SAMPLING)
    _check_library(brush)
    assert brush.coverage.min() == 1.0 and np.array_equal(brush.known, brush.coverage)
    # packed (metallic, roughness, 0): metallic defaults to 0
    np.testing.assert_allclose(brush.material[..., 1], 0.7, atol=1e-6)
    assert brush.material[..., 0].max() == 0.0 and brush.material[..., 2].max() == 0.0
    # the normal map's tilt shows in the camera-frame normals (cameras look straight at the
    # square, so the tilt is 0.6 in the image plane whatever the camera's roll)
    np.testing.assert_allclose(np.linalg.norm(brush.normals[..., :2], axis=-1), 0.6, atol=1e-3)
    assert brush.reference.shape == (64, 64, 3)


def test_a_mesh_brush_samples_the_texture_and_needs_one(ball):
    brush = brush_from_mesh(ball.mesh, ball.texture, np.random.default_rng(2), SAMPLING)
    _check_library(brush)
    assert np.array_equal(brush.known, brush.coverage) and brush.source == "mesh"
    assert brush.reference.max() > 0.1  # a render of the textured mesh
    with pytest.raises(ValueError, match="the mesh has no texture to make a brush from"):
        brush_from_mesh(ball.mesh, None, np.random.default_rng(2), SAMPLING)


def test_the_brush_artifact_round_trips_byte_for_byte(ball, tmp_path):
    rng = np.random.default_rng(3)
    maps = MaterialMaps(
        rng.random((8, 8, 3)).astype(np.float32), None, None, np.full((8, 8), 0.2, np.float32)
    )
    brush = brush_from_material(maps, rng, PatchSampling(count=4, resolution=16))
    save_brush(tmp_path / "a", brush)
    back = load_brush(tmp_path / "a")
    for name in ("albedo", "known", "coverage", "normals", "positions", "reference", "material",
                 "features"):
        assert np.array_equal(getattr(back, name), getattr(brush, name)), name
    assert back.source == "material" and back.info == brush.info
    save_brush(tmp_path / "b", back)
    for name in ("patches.npz", "brush.json"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    with pytest.raises(FileNotFoundError, match="holds no brush"):
        load_brush(tmp_path)
    # a brush written before features were stored still loads, without them
    arrays = dict(np.load(tmp_path / "a" / "patches.npz"))
    del arrays["features"]
    np.savez(tmp_path / "a" / "patches.npz", **arrays)
    assert load_brush(tmp_path / "a").features is None


def test_material_folders_are_read_by_file_name(tmp_path):
    write_png(tmp_path / "Rock_BaseColor.png", np.full((4, 4, 3), 0.5), srgb=True)
    normal = np.zeros((4, 4, 3))
    normal[..., 1], normal[..., 2] = 0.6, 0.8  # tangent-space (0, 0.6, 0.8) as DirectX stores it
    write_png(tmp_path / "Rock_NormalDX.png", (normal + 1) / 2, bits=16, srgb=False)
    write_png(tmp_path / "Rock_Metalness.png", np.full((4, 4), 1.0), srgb=False)
    (tmp_path / "notes.txt").write_text("not a map")
    maps = read_material_folder(tmp_path)
    np.testing.assert_allclose(maps.albedo, 0.5, atol=3e-3)  # sRGB on disk, linear in memory
    np.testing.assert_allclose(maps.normal[0, 0], [0.0, -0.6, 0.8], atol=1e-4)  # +Y flipped
    assert maps.roughness is None and maps.metallic.max() == 1.0
    assert pack_material(maps.metallic, maps.roughness)[0, 0].tolist() == [1.0, 0.5, 0.0]


def test_a_material_folder_without_albedo_is_refused(tmp_path):
    write_png(tmp_path / "normal.png", np.full((4, 4, 3), 0.5), srgb=False)
    with pytest.raises(FileNotFoundError, match=r"has no albedo map .files: normal.png.: add e.g."):
        read_material_folder(tmp_path)
    write_png(tmp_path / "albedo.png", np.full((4, 4, 3), 0.5))
    write_png(tmp_path / "diffuse.png", np.full((4, 4, 3), 0.5))
    with pytest.raises(ValueError, match="has 2 albedo maps"):
        read_material_folder(tmp_path)
