"""Writes a randomly initialised tiny model folder (the fill only needs one that runs)."""

import torch

from pipeline import Context, stage
from stages.model.folder import save_denoiser
from stages.model.objective import make_objective
from stages.model.training import build_model
from tests.model.synthetic import tiny_config


@stage(inputs={"mesh": "prepare_mesh.mesh"}, outputs={"model": "model/"})
def train(ctx: Context) -> None:
    torch.manual_seed(ctx.seed % 2**31)
    save_denoiser(
        ctx.outputs["model"], build_model(tiny_config()), make_objective("posterior_flow")
    )
