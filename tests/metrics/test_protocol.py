"""The evaluation protocol's renders: every method's images from one ray cast per camera are
those `render_patches` gives each texture alone."""

from __future__ import annotations

import numpy as np

from stages.geometry.lit import orbit_cameras
from stages.geometry.patches import render_patches
from stages.geometry.raycast import RayCaster, render_gbuffer
from stages.geometry.texture import render_material
from stages.metrics.protocol import (
    EvalCameras,
    evaluate_method,
    method_renders,
    reference_renders,
    truth_swd,
)
from tests.geometry.render_meshes import uv_sphere


def _scene(count: int, size: int):
    """A UV sphere, its ray caster and evaluation cameras: 3 unseen, `count - 3` known and an
    opposite one, `size` px."""
    sphere = uv_sphere()
    cams = orbit_cameras(count, size=size, elevation_deg=30.0)
    return sphere, RayCaster(sphere), EvalCameras(unseen=cams[:3], known=cams[3:],
                                                  opposite=orbit_cameras(1, size)[0])


def test_method_renders_are_those_of_each_texture_rendered_alone():
    sphere, caster, eval_cams = _scene(5, 32)
    rng = np.random.default_rng(0)
    textures = {"a": rng.random((64, 64, 3), dtype=np.float32),
                "b": rng.random((32, 32, 3), dtype=np.float32)}
    renders = method_renders(sphere, caster, eval_cams, textures)
    assert list(renders) == ["a", "b"]
    for name, texture in textures.items():
        unseen = render_patches(sphere, caster, eval_cams.unseen, texture).albedo
        known = render_patches(sphere, caster, eval_cams.known, texture).albedo
        opposite = render_material(render_gbuffer(sphere, eval_cams.opposite, caster),
                                   texture).albedo
        assert renders[name].unseen.dtype == unseen.dtype == np.float32
        assert np.array_equal(renders[name].unseen, unseen)
        assert np.array_equal(renders[name].known, known)
        assert np.array_equal(renders[name].opposite, opposite)
    assert not np.array_equal(renders["a"].unseen, renders["b"].unseen)


def test_method_renders_leave_out_a_region_without_cameras():
    sphere = uv_sphere()
    eval_cams = EvalCameras(unseen=[], known=orbit_cameras(2, size=16),
                            opposite=orbit_cameras(1, 16)[0])
    renders = method_renders(sphere, RayCaster(sphere), eval_cams,
                             {"a": np.zeros((8, 8, 3), np.float32)})
    assert renders["a"].unseen is None and renders["a"].known.shape == (2, 16, 16, 3)


def test_the_truths_own_swd_is_what_the_truth_as_a_method_scores():
    sphere, caster, eval_cams = _scene(6, 64)
    rng = np.random.default_rng(1)
    partial, truth = rng.random((2, 64, 64, 3), dtype=np.float32)
    alpha = np.ones((64, 64), np.float32)
    ref = reference_renders(sphere, caster, eval_cams, partial, alpha, truth)
    mapped = np.ones((64, 64), bool)
    flat = np.full_like(truth, 0.5)
    renders = method_renders(sphere, caster, eval_cams, {"truth": truth, "flat": flat})
    scored = {name: evaluate_method(ref, r, tex, mapped, alpha, truth,
                                    np.random.default_rng(3))["swd"]
              for (name, r), tex in zip(renders.items(), (truth, flat), strict=True)}
    assert truth_swd(ref, np.random.default_rng(3)) == scored["truth"]
    # a flat texture is further from the known patches of noise than the truth's noise is
    assert scored["flat"] > scored["truth"] > 0.0
    no_truth = reference_renders(sphere, caster, eval_cams, partial, alpha, None)
    assert np.isnan(truth_swd(no_truth, np.random.default_rng(3)))
