"""Interactive fill with an oracle model: the selection is regenerated, the margin blended, and
nothing else changes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stages.apps.brush import MaterialMaps, PatchSampling, brush_from_material, brush_from_mesh
from stages.apps.complete import DILATION, HOLE_FILL, MODEL
from stages.apps.coverage import CameraSettings
from stages.apps.fill import (
    FillSettings,
    blend_weights,
    fill_texture,
    plan_fill,
    selection_from_faces,
    selection_from_mask,
)
from stages.apps.inpaint import reference_pool
from stages.metrics.image import psnr
from stages.model.objective import make_objective
from tests.apps.conftest import PATCH
from tests.apps.oracle import OracleDenoiser
from tests.apps.scenes import true_texture

OBJECTIVE = make_objective("diffusion")
SETTINGS = FillSettings(cameras=CameraSettings(resolution=PATCH))
SAMPLING = PatchSampling(count=16, resolution=PATCH)


def _faces_near(mesh, point, radius):
    return np.flatnonzero(np.linalg.norm(mesh.triangles.mean(axis=1) - point, axis=1) < radius)


def _chart_middle(scene):
    """The surface point of the texel deepest inside a UV chart."""
    import cv2

    depth = cv2.distanceTransform(scene.texels.mapped.astype(np.uint8), cv2.DIST_L2, 5)
    face = scene.texels.raster.face_id.reshape(-1)[np.argmax(depth)]
    return scene.mesh.triangles[face].mean(axis=0)


def _fill(scene, selection, truth, old, alpha, brush, channel="albedo"):
    plan = plan_fill(
        scene.mesh, scene.caster, scene.texels, selection, np.random.default_rng(0), SETTINGS
    )
    oracle = OracleDenoiser(OBJECTIVE)
    oracle.register(
        scene.mesh, scene.caster, [plan.cameras.cameras[c] for b in plan.batches for c in b], truth
    )
    result = fill_texture(
        plan,
        scene.mesh,
        scene.caster,
        old,
        alpha,
        reference_pool(brush, channel),
        oracle,
        OBJECTIVE,
        torch.Generator().manual_seed(0),
        SETTINGS,
    )
    return plan, result


@pytest.fixture(scope="module")
def filled(ball):
    faces = _faces_near(ball.mesh, _chart_middle(ball), 0.2)
    selection = selection_from_faces(ball.texels, faces)
    old = true_texture(ball.texels.size, seed=5)  # the texture there now
    alpha = ball.texels.mapped.astype(np.float32)
    brush = brush_from_mesh(ball.mesh, ball.texture, np.random.default_rng(1), SAMPLING)
    plan, result = _fill(ball, selection, ball.texture, old, alpha, brush)
    return faces, plan, result, old, alpha


def test_a_fill_changes_nothing_outside_the_selection_and_margin(filled):
    _, plan, result, old, alpha = filled
    outside = plan.blend == 0
    assert np.array_equal(result.texture[outside], old[outside])
    assert np.array_equal(result.alpha, alpha)
    margin = (plan.blend > 0) & ~plan.selection
    assert margin.sum() > 0.5 * plan.selection.sum()  # a 4-texel ring around the selection


def test_every_texel_of_every_selected_face_is_written(filled, ball):
    faces, plan, result, _, _ = filled
    owned = np.isin(ball.texels.raster.face_id, faces)
    assert np.array_equal(owned, plan.selection)
    assert np.isin(result.source[owned], [MODEL, DILATION, HOLE_FILL]).all()
    assert result.coverage["model"] > 0.95 and result.coverage["empty"] == 0.0


def test_the_selection_gets_the_true_texture_and_the_margin_a_blend(filled, ball):
    _, plan, result, old, _ = filled
    sel = plan.selection
    assert psnr(result.texture[sel], ball.texture[sel]) > 35.0
    margin = (plan.blend > 0) & ~sel & ball.texels.mapped
    w = plan.blend[margin][:, None]
    expected = w * ball.texture[margin] + (1 - w) * old[margin]
    written = np.abs(result.texture[margin] - old[margin]).max(axis=1) > 0
    assert written.mean() > 0.95
    error = np.abs(result.texture[margin][written] - expected[written]).max(axis=1)
    # (texels at UV chart borders read pixels of the chart across the seam: a few differ)
    assert error.mean() < 0.005 and np.mean(error < 0.02) > 0.98


def test_without_a_texture_the_margin_is_written_outright(ball):
    faces = _faces_near(ball.mesh, ball.mesh.vertices[100], 0.25)
    selection = selection_from_faces(ball.texels, faces)
    t = ball.texels.size
    brush = brush_from_mesh(ball.mesh, ball.texture, np.random.default_rng(1), SAMPLING)
    plan, result = _fill(
        ball,
        selection,
        ball.texture,
        np.zeros((t, t, 3), np.float32),
        np.zeros((t, t), np.float32),
        brush,
    )
    written = result.alpha > 0
    assert written[plan.selection].all() and not written[plan.blend == 0].any()
    margin = written & ~plan.selection
    assert margin.any() and psnr(result.texture[written], ball.texture[written]) > 35.0


def test_a_material_fill_with_a_material_brush(ball):
    """PBR: the packed material texture, filled from a material brush."""
    rng = np.random.default_rng(2)
    maps = MaterialMaps(
        rng.random((16, 16, 3)).astype(np.float32),
        None,
        np.full((16, 16), 0.3, np.float32),
        np.full((16, 16), 0.9, np.float32),
    )
    brush = brush_from_material(maps, rng, SAMPLING)
    truth = np.zeros_like(ball.texture)
    truth[..., 0], truth[..., 1] = 0.9, ball.texture[..., 1]
    faces = _faces_near(ball.mesh, ball.mesh.vertices[300], 0.25)
    selection = selection_from_faces(ball.texels, faces)
    t = ball.texels.size
    _, result = _fill(
        ball,
        selection,
        truth,
        np.zeros((t, t, 3), np.float32),
        np.zeros((t, t), np.float32),
        brush,
        channel="material",
    )
    assert psnr(result.texture[selection], truth[selection]) > 35.0
    view_brush = brush_from_mesh(ball.mesh, ball.texture, rng, SAMPLING)
    with pytest.raises(ValueError, match=r"the brush .from a mesh. has no material channel"):
        reference_pool(view_brush, "material")


def test_selections_from_masks_and_their_errors(ball):
    t = ball.texels.size
    mask = np.zeros((40, 40), np.float32)
    mask[:, :20] = 1.0  # the left half of the UV square
    selection = selection_from_mask(ball.texels, mask)
    assert np.array_equal(selection[:, : t // 2], ball.texels.mapped[:, : t // 2])
    assert not selection[:, t // 2 :].any()
    with pytest.raises(ValueError, match=r"the mask covers no texel of the 128\^2 texture"):
        selection_from_mask(ball.texels, np.zeros((8, 8)))
    with pytest.raises(ValueError, match=r"faces out of range: \[-1, 5000\]"):
        selection_from_faces(ball.texels, np.array([0, -1, 5000]))
    with pytest.raises(ValueError, match="a non-empty list of integer face indices"):
        selection_from_faces(ball.texels, np.array([0.5]))


def test_blend_weights_fall_linearly_over_the_margin():
    sel = np.zeros((1, 12), bool)
    sel[0, :4] = True
    w = blend_weights(sel, 3)
    np.testing.assert_allclose(w[0], [1, 1, 1, 1, 0.75, 0.5, 0.25, 0, 0, 0, 0, 0])
    assert np.array_equal(blend_weights(sel, 0), sel.astype(np.float32))
