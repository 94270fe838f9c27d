"""Test-time adaptation (`stages.apps.adapt`): the test view's patches, sampled as build_patches
samples a training view, fine-tune a copy of the model."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stages.apps.adapt import adapt_denoiser
from stages.baselines.surface import surface_data
from stages.baselines.surface_knn import texel_features
from stages.dataset.shards import PatchShards, write_index, write_view_shard
from stages.dataset.view_patches import PatchSampling, sample_view_patches
from stages.model.folder import load_denoiser, load_objective
from stages.model.training import TrainSettings, compute_losses, step_generator
from stages.views.features import conditioning_features, surface_features


def _view_shards(ball, folder, size=16, count=48, seed=0):
    surface = surface_data(ball.mesh, ball.view.texture.shape[0])
    rng = np.random.default_rng(seed)
    sample = sample_view_patches(
        ball.mesh, ball.caster, ball.view.texture, ball.view.alpha, ball.view.face_weights,
        surface, texel_features(surface, surface_features(ball.mesh, rng)),
        conditioning_features(ball.mesh), rng, PatchSampling(count=count, patch_size=size))
    (folder / "train").mkdir(parents=True)
    reference = np.zeros((16, 16, 3), np.float32)
    n = write_view_shard(folder / "train" / "v.tar", "v", sample.arrays, sample.metas, reference)
    write_index(folder, {"train": [{"view": "v", "shard": "train/v.tar", "count": n}]}, size, 16)
    return sample, PatchShards(folder)


def test_view_patches_are_known_enough_and_carry_a_held_out_prior(ball, tmp_path):
    sample, _ = _view_shards(ball, tmp_path)
    a = sample.arrays
    assert len(sample.metas) == 48 and a["albedo"].shape == (48, 16, 16, 3)
    covered = a["coverage"].sum(axis=(1, 2))
    assert (a["known"].sum(axis=(1, 2)) >= 0.3 * covered).all() and (covered > 0).all()
    assert not (a["albedo"][a["known"] == 0]).any()  # nothing of the holes leaks
    assert (a["prior"][a["coverage"] > 0] > 0).any() and not a["prior"][a["coverage"] == 0].any()
    assert a["features"].shape == (48, 16, 16, 5)
    nothing = sample_view_patches(
        ball.mesh, ball.caster, ball.view.texture, np.zeros_like(ball.view.alpha),
        ball.view.face_weights, surface_data(ball.mesh, ball.view.texture.shape[0]),
        np.zeros((*ball.view.alpha.shape, 3)), conditioning_features(ball.mesh),
        np.random.default_rng(0), PatchSampling(count=4, patch_size=16))
    assert nothing is None


def test_adaptation_lowers_the_loss_on_the_view_and_leaves_the_model_alone(
        ball, tmp_path, tiny_prior_model_folder):
    model = load_denoiser(tiny_prior_model_folder)
    objective = load_objective(tiny_prior_model_folder)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    _, shards = _view_shards(ball, tmp_path)
    batches = [shards.batch("train", 5, i, 8, prior=8, prior_kind="surface") for i in range(6)]

    def loss(m):
        with torch.no_grad():
            return np.mean([float(compute_losses(m, b, objective, step_generator(9, i),
                                                 TrainSettings(), augment=False).total)
                            for i, b in enumerate(batches)])

    adapted = adapt_denoiser(model, objective, shards, steps=40, lr=1e-3, batch_size=8, seed=1)
    again = adapt_denoiser(model, objective, shards, steps=40, lr=1e-3, batch_size=8, seed=1)
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())
    assert not adapted.training
    assert all(torch.equal(v, again.state_dict()[k]) for k, v in adapted.state_dict().items())
    assert loss(adapted) < 0.9 * loss(model)
    with pytest.raises(ValueError, match="steps >= 1"):
        adapt_denoiser(model, objective, shards, steps=0, lr=1e-3, batch_size=8, seed=1)
