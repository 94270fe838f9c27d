"""Fixtures of the application tests: a textured bumpy ball with one view, spot, a tiny trained
model folder."""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np
import pytest
import torch

from stages.apps.coverage import TexelMap, texel_map
from stages.geometry.mesh import Mesh
from stages.geometry.patches import render_patches, to_patch_batch
from stages.geometry.raycast import RayCaster
from stages.geometry.sampling import sample_local_cameras
from stages.model.ema import EMA
from stages.model.folder import save_denoiser
from stages.model.objective import make_objective
from stages.model.training import TrainSettings, build_model, make_optimizer, training_step
from tests.apps.scenes import View, bumpy_ball, one_view, true_texture
from tests.geometry.render_meshes import load_shared
from tests.model.synthetic import tiny_config

TEXTURE = 128  # texture side of the oracle scenes
PATCH = 32  # patch side of the oracle scenes


class Scene(NamedTuple):
    mesh: Mesh
    caster: RayCaster
    texture: np.ndarray  # (T, T, 3) the truth
    view: View  # one view's partial texture
    texels: TexelMap


def make_scene(mesh: Mesh, size: int = TEXTURE, seed: int = 0) -> Scene:
    caster = RayCaster(mesh)
    texture = true_texture(size, seed)
    view = one_view(mesh, caster, texture, seed)
    return Scene(mesh, caster, texture, view, texel_map(mesh, size))


@pytest.fixture(scope="session")
def ball() -> Scene:
    return make_scene(bumpy_ball())


@pytest.fixture(scope="session")
def spot(shared_meshes: Path) -> Scene:
    mesh, _ = load_shared(shared_meshes, "spot")
    return make_scene(mesh, 256)


@pytest.fixture(scope="session")
def tiny_model_folder(tmp_path_factory: pytest.TempPathFactory, ball: Scene) -> Path:
    """A tiny UNet (16 px patches) trained for a few steps on patches of the ball."""
    return _tiny_model(tmp_path_factory, ball)


@pytest.fixture(scope="session")
def tiny_prior_model_folder(tmp_path_factory: pytest.TempPathFactory, ball: Scene) -> Path:
    """The same, recorded as a model trained with a geometry prior of 8 sources (so `complete`
    shows it a prior in its targets' holes)."""
    return _tiny_model(tmp_path_factory, ball, geometry_prior=8)


def _tiny_model(tmp_path_factory: pytest.TempPathFactory, ball: Scene, **config: object) -> Path:
    config = tiny_config(**config)
    torch.manual_seed(0)
    model = build_model(config)
    settings = TrainSettings(lr=1e-3)
    optimizer, ema = make_optimizer(model, settings), EMA(model, settings.ema_decay)
    rng = np.random.default_rng(0)
    weights = ball.mesh.face_areas
    cameras = sample_local_cameras(ball.mesh, weights, 8, rng, resolution=16).cameras
    patches = render_patches(ball.mesh, ball.caster, cameras, ball.texture)
    batch = to_patch_batch(patches, ball.view.image)
    objective = make_objective("diffusion")
    for step in range(3):
        generator = torch.Generator().manual_seed(step)
        training_step(model, optimizer, ema, batch, objective, generator, settings)
    folder = tmp_path_factory.mktemp("model")
    with ema.applied(model):
        save_denoiser(folder, model, objective, training={"steps": 3})
    return folder
