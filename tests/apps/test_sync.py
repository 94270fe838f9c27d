"""Synchronised diffusion: fusion in UV space, the guidance step, re-noise-and-finish."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stages.apps.coverage import (
    CameraSettings,
    TexelProjection,
    camera_set,
    candidate_cameras,
)
from stages.apps.sync import (
    DiffusionSettings,
    UVFusion,
    fuse_patches,
    sampling_settings,
    synchronised_sample,
)
from stages.geometry.patches import render_patches, to_patch_batch
from stages.model.batch import make_conditions
from stages.model.objective import make_objective
from tests.apps.conftest import PATCH
from tests.apps.oracle import OracleDenoiser

OBJECTIVE = make_objective("diffusion")


def test_fuse_patches_takes_weighted_means_per_texel():
    images = np.zeros((2, 2, 2, 1), np.float32)
    images[0] = 1.0
    images[1] = 4.0
    a = TexelProjection(
        np.array([3, 5]),
        np.array([[0.5, 0.5], [1.5, 0.5]], np.float32),
        np.array([1.0, 1.0], np.float32),
    )
    b = TexelProjection(
        np.array([5, 9]),
        np.array([[0.5, 1.5], [1.5, 1.5]], np.float32),
        np.array([3.0, 2.0], np.float32),
    )
    v = fuse_patches(images, [a, b])
    assert v.texels.tolist() == [3, 5, 9]
    np.testing.assert_allclose(v.colour[:, 0], [1.0, (1.0 + 3 * 4.0) / 4, 4.0])
    np.testing.assert_allclose(v.weight, [1.0, 4.0, 2.0])
    with pytest.raises(ValueError, match="pass one projection per patch"):
        fuse_patches(images, [a])


def _overlapping_pair(scene):
    cams = candidate_cameras(scene.mesh, np.random.default_rng(0), CameraSettings(resolution=PATCH))
    s = camera_set(scene.mesh, scene.caster, scene.texels, cams)
    first = s.projections[0].texels
    shared = [len(np.intersect1d(first, p.texels)) for p in s.projections[1:]]
    j = 1 + int(np.argmax(shared))
    return [cams[0], cams[j]], [s.projections[0], s.projections[j]]


def test_uv_fusion_makes_overlapping_targets_agree(ball):
    cams, projections = _overlapping_pair(ball)
    patches = render_patches(ball.mesh, ball.caster, cams)
    t = ball.texels.size
    fusion = UVFusion(projections, patches.gbuffers, np.zeros((t, t, 3)), np.zeros((t, t)))
    images = np.stack([np.full((PATCH, PATCH, 3), 0.2), np.full((PATCH, PATCH, 3), 0.8)])
    texture, defined = fusion.fused_texture(images.astype(np.float32))
    a, b = projections[0], projections[1]
    shared = np.intersect1d(a.texels, b.texels)
    only_a = np.setdiff1d(a.texels, b.texels)
    flat = texture.reshape(-1, 3)[:, 0]
    wa = dict(zip(a.texels.tolist(), a.weight.tolist(), strict=True))
    wb = dict(zip(b.texels.tolist(), b.weight.tolist(), strict=True))
    expected = [(0.2 * wa[k] + 0.8 * wb[k]) / (wa[k] + wb[k]) for k in shared.tolist()]
    assert len(shared) > 20
    np.testing.assert_allclose(flat[shared], expected, atol=1e-6)
    np.testing.assert_allclose(flat[only_a], 0.2, atol=1e-6)
    assert defined.reshape(-1)[np.union1d(a.texels, b.texels)].min() == 1.0
    out = fusion(images.astype(np.float32))
    assert out.shape == images.shape
    # the first target now shows values between its own 0.2 and the other's 0.8
    assert out[0].max() > 0.25 and out[0].min() == pytest.approx(0.2, abs=1e-6)


def _oracle_batch(scene, objective=OBJECTIVE):
    cams, projections = _overlapping_pair(scene)
    oracle = OracleDenoiser(objective)
    oracle.register(scene.mesh, scene.caster, cams, scene.texture)
    patches = render_patches(
        scene.mesh, scene.caster, cams, scene.texture, np.zeros(scene.texture.shape[:2], np.float32)
    )
    batch = to_patch_batch(patches, scene.view.image)
    truth = render_patches(scene.mesh, scene.caster, cams, scene.texture).albedo
    t = scene.texels.size
    fusion = UVFusion(projections, patches.gbuffers, np.zeros((t, t, 3)), np.zeros((t, t)))
    return oracle, make_conditions(batch, batch.known), truth, fusion


@pytest.mark.parametrize(("sync", "calls"), [(0, 20), (8, 8 + 18), (3, 3 + 18)])
def test_synchronised_sampling_stops_after_the_sync_steps_and_finishes(ball, sync, calls):
    oracle, conditions, truth, fusion = _oracle_batch(ball)
    settings = DiffusionSettings(steps=20, sync_steps=sync, renoise_steps=18)
    albedo = synchronised_sample(
        oracle,
        conditions,
        OBJECTIVE,
        torch.Generator().manual_seed(0),
        torch.ones(2, dtype=torch.bool),
        settings,
        fusion,
    )
    assert oracle.calls == calls
    np.testing.assert_allclose(albedo.permute(0, 2, 3, 1).numpy(), truth, atol=1e-4)


@pytest.mark.parametrize(("steps", "sync", "renoise", "calls", "atol"),
                         [(5, 1, 4, 5, 1e-4), (1, 1, 1, 1, 1e-2), (5, 0, 4, 5, 1e-4)])
def test_posterior_flow_fuses_the_mean_then_finishes(ball, steps, sync, renoise, calls, atol):
    objective = make_objective("posterior_flow")
    oracle, conditions, truth, fusion = _oracle_batch(ball, objective)
    albedo = synchronised_sample(
        oracle, conditions, objective, torch.Generator().manual_seed(0),
        torch.ones(2, dtype=torch.bool), DiffusionSettings(steps, sync, renoise), fusion)
    # the mean alone (steps 1) is returned as fused: texel resampling blurs it a little
    assert oracle.calls == calls
    np.testing.assert_allclose(albedo.permute(0, 2, 3, 1).numpy(), truth, atol=atol)


def test_sampling_settings_follow_the_objective():
    posterior, diffusion = make_objective("posterior_flow"), make_objective("diffusion")
    assert sampling_settings(posterior) == DiffusionSettings(1, 1, 1)  # the mean alone
    assert sampling_settings(posterior, steps=5) == DiffusionSettings(5, 1, 4)
    assert sampling_settings(diffusion) == DiffusionSettings(20, 8, 18)
    assert sampling_settings(diffusion, steps=10) == DiffusionSettings(10, 8, 8)
    assert sampling_settings(diffusion, 10, 2, 5, 0.5, True) == DiffusionSettings(
        10, 2, 5, 0.5, True)


def test_diffusion_settings_are_checked():
    with pytest.raises(ValueError, match=r"sync_steps must be in 0..steps = 0..20"):
        DiffusionSettings(sync_steps=21)
    with pytest.raises(ValueError, match=r"renoise_steps must be in 1..steps = 1..10"):
        DiffusionSettings(steps=10, renoise_steps=0)
