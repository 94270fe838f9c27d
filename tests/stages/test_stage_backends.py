"""Stage-level paths the smoke DAG does not take: views from a folder, and export with and
without a completed texture."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import trimesh

from stages.export import ExportParams, export
from stages.generate_views import GenerateViewsParams, generate_views
from stages.io.artifacts import write_json
from stages.io.images import read_image, write_png
from tests.media import mp4_stream
from tests.runstage import run_stage


def _view_inputs(smoke_data):
    return {"mesh": smoke_data.path("prepare_mesh", "mesh"),
            "cameras": smoke_data.path("sample_cameras", "cameras"),
            "controls": smoke_data.path("render_controls", "controls"),
            "prompts": smoke_data.path("prompts", "prompts")}


def test_folder_backend_takes_views_made_elsewhere(smoke_data, tmp_path):
    views = smoke_data.path("generate_views", "views")
    ids = json.loads((views / "index.json").read_text())["views"]
    folder = tmp_path / "made_elsewhere"
    folder.mkdir()
    for view in ids:  # e.g. ComfyUI output saved as <view id>.png
        shutil.copy(views / view / "image.png", folder / f"{view}.png")
    params = GenerateViewsParams(backend="folder", folder=folder)
    out = run_stage(generate_views, params, _view_inputs(smoke_data), tmp_path / "gen")
    index = json.loads((out["views"] / "index.json").read_text())
    assert index["backend"] == "folder" and not index["ground_truth"]
    assert set(index["views"]) <= set(ids) and len(index["views"]) >= len(ids) - 1
    first = ids[0]
    assert np.array_equal(read_image(out["views"] / first / "image.png"),
                          read_image(views / first / "image.png"))
    assert not any(out["ground_truth"].iterdir())  # no ground truth from a folder
    # A missing view is named in the error.
    (folder / f"{ids[1]}.png").unlink()
    with pytest.raises(Exception, match=ids[1]):
        run_stage(generate_views, params, _view_inputs(smoke_data), tmp_path / "gen2")


def test_export_with_a_completed_texture_and_without_one(smoke_data, tmp_path):
    mesh = smoke_data.path("prepare_mesh", "mesh")
    out = run_stage(export, ExportParams(formats=("glb", "obj")), {"mesh": mesh, "texture": None},
                    tmp_path / "plain", mesh="urchin")
    assert json.loads((out["asset"] / "export.json").read_text())["texture"] == \
        "none (plain grey)"
    texture = tmp_path / "texture"
    texture.mkdir()
    rng = np.random.default_rng(0)
    write_png(texture / "albedo.png", rng.random((256, 256, 3)).astype(np.float32), bits=16)
    write_json(texture / "coverage.json", {"model": 1.0})
    out = run_stage(export, ExportParams(), {"mesh": mesh, "texture": texture},
                    tmp_path / "textured", mesh="urchin")
    files = sorted(p.name for p in out["asset"].iterdir())
    assert {"urchin.glb", "urchin.usdc", "urchin.usdz", "urchin.obj", "urchin.mtl"} <= set(files)
    assert json.loads((out["asset"] / "export.json").read_text())["texture"] == "completed"
    scene = trimesh.load(out["asset"] / "urchin.glb")
    (geometry,) = scene.geometry.values()
    image = geometry.visual.material.baseColorTexture
    assert image.size == (256, 256)
    assert out["preview"].stat().st_size > 1000
    assert mp4_stream(out["turntable"]) == ("h264", 48, (256, 256))

