"""Test-time adaptation: a copy of the model fine-tuned on the test view's own patches before it
completes the texture.

`train` fits the model to the mesh's generated views, each with its own appearance; the test
view's appearance reaches the model only in context (references, kept pixels, the prior in the
holes). Adapting trains on the test view's known region itself, sampled and masked exactly as
the training data are (`stages.dataset.view_patches`, the training mask mixture, the same
objective and losses), but without colour augmentation: what is to be learned is how this
appearance's colour follows this mesh's geometry. The model is copied; the one passed in (which
`complete` keeps loaded across meshes) is not changed.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import TYPE_CHECKING

from stages.dataset.shards import PatchShards

if TYPE_CHECKING:
    from stages.model.denoiser import Denoiser
    from stages.model.objective import Objective


def adapt_denoiser(
    model: Denoiser,
    objective: Objective,
    shards: PatchShards,
    *,
    steps: int,
    lr: float,
    batch_size: int,
    seed: int,
    device: str = "cpu",
    prior_kind: str = "mixed",
    on_step: Callable[[float], None] = lambda loss: None,
) -> Denoiser:
    """A copy of `model` fine-tuned `steps` steps on the "train" split of `shards` (the test
    view's patches), batches of `batch_size` drawn at random as a function of (seed, step);
    returns the EMA weights (warm-up decay, so the average covers the last steps), in eval mode.

    prior_kind : the prior the holes show, for a model trained with a geometry prior (as
                 `train`'s `prior`)
    on_step    : called with each step's loss
    """
    from stages.model.augment import ColourAugment
    from stages.model.ema import EMA
    from stages.model.training import TrainSettings, make_optimizer, step_generator, training_step

    if steps < 1 or lr <= 0 or batch_size < 1:
        raise ValueError(f"adaptation needs steps >= 1, lr > 0 and batch_size >= 1, got "
                         f"{steps}, {lr}, {batch_size}")
    adapted = copy.deepcopy(model)
    settings = TrainSettings(lr=lr, colour=ColourAugment(probability=0.0))
    optimizer = make_optimizer(adapted, settings)
    ema = EMA(adapted, settings.ema_decay)
    k = adapted.config.geometry_prior
    for step in range(steps):
        batch = shards.batch("train", seed, step, batch_size, "random", k, prior_kind)
        logs = training_step(adapted, optimizer, ema, batch.to(device), objective,
                             step_generator(seed, step), settings)
        on_step(logs["loss"])
    ema.copy_to(adapted)
    return adapted.eval()
