"""The files of the applications: model folders, texture folders, partial textures, face lists."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from stages.apps.artifacts import (
    PartialView,
    TextureArtifact,
    read_camera,
    read_faces,
    read_partial_view,
    read_texture_folder,
    split_test_view,
    write_texture_folder,
)
from stages.geometry.cameras import Camera
from stages.io.images import write_png
from stages.model.folder import load_denoiser, load_objective, save_denoiser
from stages.model.objective import make_objective
from stages.model.training import build_model
from tests.model.synthetic import synthetic_batch, tiny_config


def test_a_model_folder_round_trips_weights_and_objective(tmp_path):
    torch.manual_seed(0)
    model = build_model(tiny_config())
    objective = make_objective("diffusion", num_timesteps=500)
    save_denoiser(tmp_path, model, objective, training={"steps": 7})
    loaded = load_denoiser(tmp_path)
    assert loaded.config == model.config and not loaded.training
    for (name, a), (_, b) in zip(
        model.state_dict().items(), loaded.state_dict().items(), strict=True
    ):
        assert torch.equal(a, b), name
    assert load_objective(tmp_path).to_dict() == objective.to_dict()
    assert load_objective(tmp_path).schedule.num_timesteps == 500
    meta = json.loads((tmp_path / "config.json").read_text())
    assert meta["format"] == "gloss.model" and meta["training"] == {"steps": 7}
    batch = synthetic_batch(2, 16)
    from stages.model.batch import make_conditions

    enc = loaded.encode_conditions(make_conditions(batch, batch.known))
    time = torch.tensor([5.0, 9.0])
    assert loaded(torch.zeros(2, 3, 16, 16), time, enc).shape == (2, 3, 16, 16)


def test_model_folders_that_do_not_fit_are_refused(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"holds no model .config.json missing."):
        load_denoiser(tmp_path)
    save_denoiser(tmp_path, build_model(tiny_config()), make_objective("posterior_flow"))
    meta = json.loads((tmp_path / "config.json").read_text())
    meta["model"]["channels"] = [16, 48]
    (tmp_path / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"does not fit its config.json"):
        load_denoiser(tmp_path)
    meta["format"] = "other"
    (tmp_path / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"expected gloss.model version 2"):
        load_objective(tmp_path)


def test_texture_folders_round_trip_their_png_codes(tmp_path):
    rng = np.random.default_rng(0)
    albedo = rng.random((16, 16, 3)).astype(np.float32)
    alpha = (rng.random((16, 16)) > 0.3).astype(np.float32)
    material = rng.random((16, 16, 3)).astype(np.float32)
    write_texture_folder(tmp_path / "a", TextureArtifact(albedo, alpha, {"model": 0.5}, material))
    back = read_texture_folder(tmp_path / "a")
    assert np.array_equal(back.alpha, alpha) and back.coverage == {"model": 0.5}
    np.testing.assert_allclose(back.albedo, albedo, atol=1e-4)
    np.testing.assert_allclose(back.material, material, atol=1e-4)
    # what is read and written again gives the same bytes: untouched texels stay bit-identical
    write_texture_folder(tmp_path / "b", back)
    for name in ("albedo.png", "alpha.png", "material.png", "coverage.json"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    with pytest.raises(FileNotFoundError, match="holds no texture"):
        read_texture_folder(tmp_path)


def test_partial_views_splits_and_cameras_are_read(tmp_path):
    (tmp_path / "view-0003").mkdir()
    texture = np.full((8, 8, 3), 0.5, np.float32)
    alpha = np.zeros((8, 8), np.float32)
    alpha[:4] = 1.0
    write_png(tmp_path / "view-0003" / "texture.png", texture * alpha[..., None], bits=16)
    write_png(tmp_path / "view-0003" / "alpha.png", alpha, srgb=False)
    np.save(tmp_path / "view-0003" / "face_weights.npy", np.full(10, 0.1, np.float32))
    (tmp_path / "index.json").write_text(json.dumps({"views": ["view-0003"], "texture_size": 8}))
    view = read_partial_view(tmp_path, "view-0003")
    assert isinstance(view, PartialView) and np.array_equal(view.alpha, alpha)
    np.testing.assert_allclose(view.texture[:4], 0.5, atol=1e-4)
    assert view.texture[4:].max() == 0.0 and view.face_weights.shape == (10,)
    with pytest.raises(
        ValueError,
        match=r"view 'view-0001' has no partial texture .kept views: "
        "view-0003.",
    ):
        read_partial_view(tmp_path, "view-0001")
    split = tmp_path / "split.json"
    split.write_text(json.dumps({"train": [], "eval": [], "test": ["view-0003", "view-0005"]}))
    assert split_test_view(split, 1) == "view-0005"
    with pytest.raises(ValueError, match="the split has 2 test views"):
        split_test_view(split, 2)
    camera = Camera((0.0, 0.0, 2.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 0.7, 32, 32)
    cameras = tmp_path / "cameras.json"
    cameras.write_text(json.dumps({"cameras": [{"id": "view-0003", **camera.to_dict()}]}))
    assert read_camera(cameras, "view-0003") == camera
    with pytest.raises(ValueError, match="no camera 'view-0009'"):
        read_camera(cameras, "view-0009")


def test_face_lists_are_integers_separated_by_spaces_or_commas(tmp_path):
    path = tmp_path / "faces.txt"
    path.write_text("3 4,5\n 10\n")
    assert read_faces(path).tolist() == [3, 4, 5, 10]
    path.write_text("3 four")
    with pytest.raises(ValueError, match=r"face lists hold integer face indices .* got 'four'"):
        read_faces(path)
