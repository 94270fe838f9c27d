"""The evaluate stage on the smoke mesh's views: a perfect completion scores perfectly, the
baselines keep every known texel, and the report names every method and opens its images."""

from __future__ import annotations

import json
import re

import numpy as np

from stages.evaluate import EvaluateParams, evaluate
from stages.io.artifacts import read_split, write_json
from stages.io.images import read_image, write_png
from tests.runstage import run_stage


def test_a_perfect_completion_scores_perfectly_and_the_report_names_every_method(
        smoke_data, tmp_path):
    view = read_split(smoke_data.path("sample_cameras", "split"))["test"][0]
    truth = read_image(smoke_data.path("generate_views", "ground_truth") / view / "texture.png")
    completion = tmp_path / "completion"
    completion.mkdir()
    write_png(completion / "albedo.png", truth[..., :3], bits=16)
    write_png(completion / "alpha.png", np.ones(truth.shape[:2], np.float32), srgb=False)
    write_json(completion / "coverage.json", {"view": view, "model": 1.0})
    inputs = {
        "mesh": smoke_data.path("prepare_mesh", "mesh"),
        "cameras": smoke_data.path("sample_cameras", "cameras"),
        "split": smoke_data.path("sample_cameras", "split"),
        "views": smoke_data.path("generate_views", "views"),
        "ground_truth": smoke_data.path("generate_views", "ground_truth"),
        "partial_textures": smoke_data.path("backproject", "partial_textures"),
        "completion": completion, "no_geometry": None, "per_patch": None,
    }
    params = EvaluateParams(baselines=("telea", "nearest"), patches=12, patch_resolution=64,
                            turntable_frames=2)
    out = run_stage(evaluate, params, inputs, tmp_path / "evaluate")
    metrics = json.loads(out["metrics"].read_text())
    methods = metrics["methods"]
    assert set(methods) == {"gloss", "telea", "nearest"}
    assert metrics["view"] == view and metrics["ground_truth"] == "views"
    gloss = methods["gloss"]
    assert gloss["ssim_unseen"] == 1.0 and gloss["psnr_unseen"] == "inf"
    assert gloss["ssim_opposite"] > 0.999
    for name in ("telea", "nearest"):
        assert methods[name]["known_error"] < 1e-6  # known texels are kept
        assert methods[name]["ssim_unseen"] < 0.95
        assert methods[name]["swd_gt"] > gloss["swd_gt"]
    assert gloss["lpips"] == {"available": False, "reason": gloss["lpips"]["reason"]}
    assert "lpips_onnx" in gloss["lpips"]["reason"] or "no" in gloss["lpips"]["reason"]
    # The report: one page naming every method, whose images all exist.
    html = (out["report"] / "index.html").read_text()
    for name in ("gloss", "telea", "nearest"):
        assert name in html
    assert "gloss is best on " in html  # the verdict line, and the best of a column in bold
    assert "psnr_unseen ↑" in html and "swd ↓" in html
    assert "<td><strong>inf</strong></td>" in html
    images = re.findall(r'src="([^"]+)"', html)
    assert len(images) >= 5
    assert all((out["report"] / src).is_file() for src in images)
    assert (out["report"] / "turntable.gif").stat().st_size > 1000
