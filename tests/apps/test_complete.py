"""Automatic completion with an oracle model: cameras, batching and back-projection reproduce
the true texture on the texels the view did not see."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from stages.apps.brush import PatchSampling, brush_from_view
from stages.apps.complete import (
    DILATION,
    EMPTY,
    HOLE_FILL,
    KNOWN,
    MODEL,
    CompletionResult,
    CompletionSettings,
    average_completions,
    batch_progress,
    complete_texture,
    coverage_report,
    plan_completion,
    resample_partial,
    seal_texture,
)
from stages.apps.coverage import CameraSettings
from stages.apps.inpaint import inpaint_batch, reference_pool
from stages.metrics.image import psnr
from stages.model.objective import make_objective
from stages.views.features import conditioning_features
from tests.apps.conftest import PATCH
from tests.apps.oracle import OracleDenoiser

OBJECTIVE = make_objective("diffusion")
SETTINGS = CompletionSettings(cameras=CameraSettings(resolution=PATCH))


def _complete(scene, truth, partial, alpha, settings=SETTINGS):
    plan = plan_completion(
        scene.mesh, scene.caster, scene.texels, alpha, np.random.default_rng(0), settings
    )
    oracle = OracleDenoiser(OBJECTIVE)
    oracle.register(
        scene.mesh, scene.caster, [plan.cameras.cameras[c] for b in plan.batches for c in b], truth
    )
    brush = brush_from_view(
        scene.mesh,
        scene.caster,
        partial,
        alpha,
        scene.view.face_weights,
        scene.view.image,
        np.random.default_rng(1),
        PatchSampling(count=16, resolution=PATCH),
    )
    seen = []
    result = complete_texture(
        plan,
        scene.mesh,
        scene.caster,
        partial,
        reference_pool(brush),
        oracle,
        OBJECTIVE,
        torch.Generator().manual_seed(0),
        settings,
        progress=lambda done, total: seen.append((done, total)),
    )
    assert seen == [(i, len(plan.batches)) for i in range(len(plan.batches) + 1)]  # 0 first
    return plan, result


@pytest.mark.parametrize("scene", ["ball", "spot"])
def test_oracle_completion_reproduces_the_texture(scene, request):
    s = request.getfixturevalue(scene)
    _, result = _complete(s, s.texture, s.view.texture, s.view.alpha)
    mapped = s.texels.mapped
    cov = result.coverage
    assert cov["texels"] == mapped.sum()
    assert cov["empty"] == 0.0 and cov["known"] + cov["model"] + cov["dilation"] + cov[
        "hole_fill"
    ] == pytest.approx(1.0)
    assert 1.0 - cov["empty"] >= 0.99  # covers the UV-mapped texels
    assert cov["known"] + cov["model"] >= 0.90  # written by the model, not dilation or hole fill
    assert cov["model"] / (1.0 - cov["known"]) >= 0.90
    unseen = mapped & (s.view.alpha == 0)
    assert psnr(result.texture[unseen], s.texture[unseen]) > 35.0
    known = s.view.alpha > 0
    assert np.array_equal(result.texture[known], s.view.texture[known])  # known texels kept
    assert np.all(result.source[known] == KNOWN) and result.alpha[mapped].min() == 1.0


def test_completion_of_packed_material_channels(ball):
    """PBR: (metallic, roughness, 0) completed by the same machinery (the oracle knows them)."""
    material = np.zeros_like(ball.texture)
    material[..., 0] = ball.texture[..., 2]  # metallic
    material[..., 1] = 1.0 - ball.texture[..., 1]  # roughness
    alpha = ball.view.alpha
    _, result = _complete(ball, material, material * alpha[..., None], alpha)
    unseen = ball.texels.mapped & (alpha == 0)
    assert psnr(result.texture[unseen], material[unseen]) > 35.0
    assert np.abs(result.texture[..., 2]).max() < 1e-3


def test_completion_at_another_resolution(ball):
    texture, alpha = resample_partial(ball.view.texture, ball.view.alpha, 64)
    assert texture.shape == (64, 64, 3) and set(np.unique(alpha)) <= {0.0, 1.0}
    # a texel is known only when every input texel it reads is known
    assert 0.5 * ball.view.alpha.mean() < alpha.mean() <= ball.view.alpha.mean() + 0.01
    same = resample_partial(ball.view.texture, ball.view.alpha, 128)
    assert np.array_equal(same[0], ball.view.texture) and np.array_equal(same[1], ball.view.alpha)


def test_a_plan_of_some_texels_reaches_them_in_fewer_batches(ball):
    from scipy import ndimage

    s = ball
    known = s.view.alpha > 0
    wanted = ndimage.binary_dilation(known, iterations=3) & ~known & s.texels.mapped
    full, part = (plan_completion(s.mesh, s.caster, s.texels, s.view.alpha,
                                  np.random.default_rng(0), SETTINGS, region)
                  for region in (None, wanted))

    def reached(plan):
        out = np.zeros(s.texels.size ** 2, dtype=bool)
        for c in (c for batch in plan.batches for c in batch):
            out[plan.cameras.projections[c].texels] = True
        return out.reshape(wanted.shape)

    # as much of them as the full plan reaches (a few texels no local camera sees: hole fill)
    assert wanted.sum() > 50 and reached(part)[wanted].mean() > 0.99
    assert reached(part)[wanted].mean() >= reached(full)[wanted].mean() - 0.005
    assert not reached(part)[~wanted & ~known].all()  # it stops when the wanted are done
    assert len(part.batches) < len(full.batches), (len(part.batches), len(full.batches))
    with pytest.raises(ValueError, match="wanted must be"):
        plan_completion(s.mesh, s.caster, s.texels, s.view.alpha, np.random.default_rng(0),
                        SETTINGS, wanted[:-1])


def test_seal_dilates_seams_then_fills_holes_from_the_nearest_texel():
    t = 16
    texture = np.zeros((t, t, 3), np.float32)
    filled = np.zeros((t, t), bool)
    texture[:, :8], filled[:, :8] = 0.5, True
    mapped = np.zeros((t, t), bool)
    mapped[:, :14] = True
    source = np.where(filled, MODEL, EMPTY).astype(np.uint8)
    sealed = seal_texture(texture, filled, source, mapped, mapped, dilation=2)
    assert np.all(sealed.source[:, 8:10] == DILATION)
    assert np.all(sealed.source[:, 10:14] == HOLE_FILL)
    # unmapped texels next to the region are padded (dilation wraps around the texture edge)
    assert np.all(sealed.source[:, 14:] == EMPTY) and sealed.filled[:, 14:].all()
    np.testing.assert_allclose(sealed.texture[mapped], 0.5)
    report = coverage_report(sealed.source, mapped)
    assert report == {
        "known": 0.0,
        "model": 8 / 14,
        "dilation": 2 / 14,
        "hole_fill": 4 / 14,
        "empty": 0.0,
        "texels": 16.0 * 14,
    }


def test_batch_progress_opens_one_bar_and_advances_it():
    class Bar:
        def __init__(self, total: int) -> None:
            self.total, self.done, self.opened = total, 0, 1

        def advance(self, n: int) -> None:
            self.done += n

    bars = []
    report = batch_progress(lambda n: bars.append(Bar(n)) or bars[-1])
    for done in (1, 2, 5):
        report(done, 5)
    assert len(bars) == 1 and bars[0].total == 5 and bars[0].done == 5


def test_completion_settings_are_checked():
    with pytest.raises(ValueError, match="batch_targets and batch_references must be >= 1"):
        CompletionSettings(batch_targets=0)
    with pytest.raises(ValueError, match="min_overlap and min_new_fraction are fractions"):
        CompletionSettings(min_overlap=1.5)


def _result(texture, alpha, source, seconds):
    return CompletionResult(np.asarray(texture, np.float32), np.asarray(alpha, np.float32),
                            np.asarray(source, np.uint8), {}, {"render": seconds})


def test_average_completions_means_values_keeps_known_and_ranks_sources():
    known = np.array([[1.0, 1.0], [1.0, 1.0]])[..., None] * [0.2, 0.4, 0.6]
    a = _result(np.where([[[1], [0]], [[0], [0]]], known, 0.1), [[1, 1], [1, 0]],
                [[KNOWN, MODEL], [HOLE_FILL, EMPTY]], 1.0)
    b = _result(np.where([[[1], [0]], [[0], [0]]], known, 0.5), [[1, 1], [1, 1]],
                [[KNOWN, DILATION], [MODEL, DILATION]], 2.0)
    mapped = np.ones((2, 2), bool)
    out = average_completions([a, b], mapped)
    np.testing.assert_array_equal(out.texture[0, 0], known[0, 0].astype(np.float32))
    np.testing.assert_allclose(out.texture[0, 1], 0.3, atol=1e-6)  # mean of 0.1 and 0.5
    np.testing.assert_allclose(out.texture[1, 1], 0.5, atol=1e-6)  # only b has a value
    np.testing.assert_array_equal(out.alpha, 1.0)
    np.testing.assert_array_equal(out.source, [[KNOWN, MODEL], [MODEL, DILATION]])
    assert out.coverage == {"known": 0.25, "model": 0.5, "dilation": 0.25, "hole_fill": 0.0,
                            "empty": 0.0, "texels": 4.0}
    assert out.seconds == {"render": 3.0}
    assert average_completions([a], mapped).texture.tobytes() == a.texture.tobytes()


def test_average_completions_refuses_nothing_and_mixed_sizes():
    one = _result(np.zeros((2, 2, 3)), np.ones((2, 2)), np.full((2, 2), MODEL), 0.0)
    big = _result(np.zeros((4, 4, 3)), np.ones((4, 4)), np.full((4, 4), MODEL), 0.0)
    with pytest.raises(ValueError, match="at least one completion"):
        average_completions([], np.ones((2, 2), bool))
    with pytest.raises(ValueError, match="one texture_size"):
        average_completions([one, big], np.ones((2, 2), bool))


class _Recorder(OracleDenoiser):
    """The oracle, as a model trained with a geometry prior, keeping the conditions it saw."""

    def __init__(self, objective):
        super().__init__(objective)
        self.config = dataclasses.replace(self.config, geometry_prior=8)
        self.seen = []

    def encode_conditions(self, conditions):
        self.seen.append(conditions)
        return super().encode_conditions(conditions)


def _first_batch(s, surface_features: bool = False):
    """The ball's completion plan, its first batch and cameras, a recording model registered on
    them, and a 16-patch brush from the view."""
    plan = plan_completion(s.mesh, s.caster, s.texels, s.view.alpha, np.random.default_rng(0),
                           SETTINGS)
    batch = plan.batches[0]
    cameras = [plan.cameras.cameras[c] for c in batch]
    model = _Recorder(OBJECTIVE)
    model.config = dataclasses.replace(model.config, surface_features=surface_features)
    model.register(s.mesh, s.caster, cameras, s.texture)
    brush = brush_from_view(s.mesh, s.caster, s.view.texture, s.view.alpha, s.view.face_weights,
                            s.view.image, np.random.default_rng(1),
                            PatchSampling(count=16, resolution=PATCH))
    return plan, batch, cameras, model, brush


@pytest.mark.parametrize("prior", ["surface", "geometry"])
def test_the_targets_holes_show_the_pools_prior_texture_or_else_the_geometry_prior(ball, prior):
    s = ball
    plan, batch, cameras, model, brush = _first_batch(s)
    red = np.zeros_like(s.texture)
    red[..., 0] = 0.9
    pool = reference_pool(brush, prior_texture=red if prior == "surface" else None)
    out = inpaint_batch(model, OBJECTIVE, s.mesh, s.caster, cameras,
                        [plan.cameras.projections[c] for c in batch], s.view.texture,
                        (s.view.alpha > 0).astype(np.float32), pool, 8, SETTINGS.diffusion,
                        torch.Generator().manual_seed(0))
    c = model.seen[0]
    n = len(cameras)
    holes = (c.keep[:n, 0] == 0) & (torch.from_numpy(out.targets.coverage) > 0)
    assert holes.sum() > 100  # the targets have holes to fill
    shown = c.masked_albedo[:n].permute(0, 2, 3, 1)[holes]
    red_model_space = torch.tensor([0.8, -1.0, -1.0])
    if prior == "surface":  # the render of the prior texture, exactly
        assert torch.allclose(shown, red_model_space, atol=1e-5)
    else:  # the brush's geometry prior: the ball's own colours, nowhere that red
        assert (shown - red_model_space).abs().amax(dim=1).min() > 0.1
    # the kept pixels show the texture either way
    kept = c.keep[:n, 0] > 0
    assert torch.allclose(c.masked_albedo[:n].permute(0, 2, 3, 1)[kept],
                          2 * torch.from_numpy(out.targets.albedo)[kept] - 1, atol=1e-6)


def test_a_features_model_sees_the_features_of_targets_and_references(ball):
    s = ball
    plan, batch, cameras, model, brush = _first_batch(s, surface_features=True)
    features = conditioning_features(s.mesh)

    def run(brush=brush, features=features):
        return inpaint_batch(model, OBJECTIVE, s.mesh, s.caster, cameras,
                             [plan.cameras.projections[c] for c in batch], s.view.texture,
                             (s.view.alpha > 0).astype(np.float32), reference_pool(brush), 8,
                             SETTINGS.diffusion, torch.Generator().manual_seed(0),
                             features=features)

    out = run()
    c, n = model.seen[0], len(cameras)
    assert torch.equal(c.features[:n].permute(0, 2, 3, 1), torch.from_numpy(out.targets.features))
    assert torch.equal(c.features[n:].permute(0, 2, 3, 1),
                       torch.from_numpy(brush.features[out.references]))
    with pytest.raises(ValueError, match="surface features and the mesh's are not given"):
        run(features=None)
    with pytest.raises(ValueError, match="surface features and the brush's are not given"):
        run(brush=dataclasses.replace(brush, features=None))
