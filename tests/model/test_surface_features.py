"""Surface-feature conditioning: the features of each pixel's point reach the model, and a model
with them fine-tuned from a base without them starts as exactly that base."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from stages.geometry.cameras import Camera
from stages.geometry.mesh import Mesh
from stages.geometry.patches import render_patches, to_patch_batch
from stages.geometry.raycast import RayCaster
from stages.geometry.shapes import bumpy_sphere
from stages.model.batch import make_conditions
from stages.model.config import FEATURE_CHANNELS, ModelConfig
from stages.model.folder import fine_tune_config, load_weights, save_denoiser
from stages.model.objective import make_objective
from stages.model.training import build_model
from stages.views.features import FEATURE_NAMES, conditioning_features
from tests.model.synthetic import synthetic_batch, tiny_config

RUNTIME = {"attention": "batch", "attention_group": 0}


def _with_features(batch, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    b, _, h, w = batch.albedo.shape
    features = (2 * torch.rand(b, FEATURE_CHANNELS, h, w, generator=g) - 1) * batch.coverage
    return dataclasses.replace(batch, features=features)


def test_the_layout_and_its_errors():
    assert len(FEATURE_NAMES) == FEATURE_CHANNELS
    config = ModelConfig(surface_features=True)
    assert config.condition_channels[-1] == ("features", FEATURE_CHANNELS)
    with pytest.raises(ValueError, match="surface_features needs the unet backbone with geometry"):
        ModelConfig(surface_features=True, geometry=False)
    model = build_model(tiny_config(surface_features=True))
    batch = synthetic_batch(2)
    with pytest.raises(ValueError, match="conditioned on surface features and the batch has none"):
        model.encode_conditions(make_conditions(batch, batch.known))
    with pytest.raises(ValueError, match=r"features must be \(B, F, H, W\) = \(2, F, 16, 16\)"):
        dataclasses.replace(batch, features=torch.zeros(2, 5, 8, 8))


def test_a_base_widened_for_features_computes_what_the_base_did(tmp_path):
    torch.manual_seed(0)
    base = build_model(tiny_config())
    objective = make_objective("posterior_flow")
    save_denoiser(tmp_path, base, objective)
    config = fine_tune_config(tmp_path, 16, RUNTIME, surface_features=True)
    assert config.surface_features and not fine_tune_config(tmp_path, 16, RUNTIME).surface_features
    widened = build_model(config)
    load_weights(widened, tmp_path, objective)
    assert widened.conv_in.weight.shape[1] == base.conv_in.weight.shape[1] + FEATURE_CHANNELS

    batch = _with_features(synthetic_batch(4))
    z = torch.randn(4, 3, 16, 16, generator=torch.Generator().manual_seed(1))
    t = torch.full((4,), 0.7)
    with torch.no_grad():
        before = base(z, t, base.encode_conditions(make_conditions(batch, batch.known)))
        after = widened(z, t, widened.encode_conditions(make_conditions(batch, batch.known)))
        # the same sums in another order: float32 rounding only
        assert (before - after).abs().max() < 1e-5
        # the new inputs are live: weights on them make the features change the output
        torch.nn.init.normal_(widened.conv_in.weight)
        other = _with_features(batch, seed=5)
        a = widened(z, t, widened.encode_conditions(make_conditions(batch, batch.known)))
        b = widened(z, t, widened.encode_conditions(make_conditions(other, other.known)))
    assert (a - b).abs().mean() > 1e-3


def test_a_features_base_cannot_drop_them(tmp_path):
    save_denoiser(tmp_path, build_model(tiny_config(surface_features=True)),
                  make_objective("posterior_flow"))
    with pytest.raises(ValueError, match="surface_features False differs from the base model's"):
        fine_tune_config(tmp_path, 16, RUNTIME, surface_features=False)


def test_patches_carry_the_features_of_their_points():
    shape = bumpy_sphere(np.random.default_rng(3), 8, bumps=20, height=0.15)
    lo, hi = shape.vertices.min(axis=0), shape.vertices.max(axis=0)
    mesh = Mesh((shape.vertices - (lo + hi) / 2) / (hi - lo).max(), shape.faces, shape.uv)
    features = conditioning_features(mesh)
    assert features.shape == (len(mesh.vertices), 5) and features.dtype == np.float32
    assert features.min() >= -1 and features.max() <= 1
    assert np.array_equal(features, conditioning_features(mesh))  # a function of the mesh
    camera = Camera((0.0, 0.2, 1.6), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 0.6, 24, 24)
    patches = render_patches(mesh, RayCaster(mesh), [camera], features=features)
    got, hit = patches.features[0], patches.coverage[0] > 0
    assert got.shape == (24, 24, 5) and hit.mean() > 0.5
    assert np.all(got[~hit] == 0)
    # height is linear in y, so its barycentric interpolation is exact at each hit point
    y = mesh.vertices[:, 1]
    g = patches.gbuffers[0]
    centre_y = np.einsum("hwj,hwj->hw", g.bary, y[mesh.faces[np.maximum(g.face_id, 0)]])
    height = 2 * (centre_y - y.min()) / (y.max() - y.min()) - 1
    assert np.allclose(got[..., 4][hit], height[hit], atol=1e-5)
    batch = to_patch_batch(patches, np.zeros((8, 8, 3), np.float32))
    assert tuple(batch.features.shape) == (1, 5, 24, 24)
    with pytest.raises(ValueError, match=r"features must be \(V, F\) with V = "):
        render_patches(mesh, RayCaster(mesh), [camera], features=features[:-1])
