"""The train stage's pieces that do no file I/O: model and optimizer set-up, one training step,
validation and a preview, each a plain function the stage's outer loop calls:

    model = build_model(config)
    optimizer, ema = make_optimizer(model, settings), EMA(model, settings.ema_decay)
    for step in range(start, steps):
        generator = step_generator(seed, step)           # everything random in this step
        batch = <pick the step's batch with generator>   # so the batch is f(seed, step) too
        logs = training_step(model, optimizer, ema, batch, objective, generator, settings)

A training step draws, in this order and all from its generator: the colour augmentation of the
batch (`augment.colour_augment`, one transform for every patch and the reference, so the only
way to the right colours is the batch's own references and kept pixels), one time per patch from
the objective (patches of a batch are at different noise levels, which is what lets clean
references and noisy targets share a batch at inference), the hidden masks, and the noise.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Iterable
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, NamedTuple

import torch
from torch import nn

from stages.model.augment import ColourAugment, colour_augment
from stages.model.batch import PatchBatch, clean_target, make_conditions, to_albedo
from stages.model.config import ModelConfig
from stages.model.denoiser import Denoiser
from stages.model.ema import EMA
from stages.model.losses import masked_mse, structural_loss
from stages.model.masks import MaskMixture, sample_hidden_masks
from stages.model.objective import Objective, network_time
from stages.model.sampler import sample

ImageLoss = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]
"""(pred, target, mask) -> scalar, images (B, 3, H, W) in [0, 1], mask (B, 1, H, W)."""


@dataclass(frozen=True)
class TrainSettings:
    """Optimisation settings (the paper's from-scratch setting where it gives one)."""

    lr: float = 1e-4  # AdamW learning rate (paper: 1e-4)
    weight_decay: float = 0.01  # AdamW decoupled weight decay
    betas: tuple[float, float] = (0.9, 0.999)  # AdamW moment decays
    ema_decay: float = 0.999  # EMA decay after warm-up (paper: 0.999)
    grad_clip: float = 1.0  # max global gradient norm
    image_loss_weight: float = 1.0  # weight of the image-space loss; 0 disables it (ablation)
    image_loss_max_t: float = 10.0  # image-space loss where the network time 1000 t is below
    masks: MaskMixture = field(default_factory=MaskMixture)  # training mask mixture
    colour: ColourAugment = field(default_factory=ColourAugment)  # per-batch colour transforms
    precision: Literal["fp32", "bf16"] = "fp32"  # autocast dtype of the model's forward pass


class StepLosses(NamedTuple):
    """Losses of one batch (scalar tensors; `total` carries the graph)."""

    total: torch.Tensor  # target_loss + image_loss_weight * image_loss
    target_loss: torch.Tensor  # masked MSE to the objective's target over known pixels
    image_loss: torch.Tensor  # image-space loss of patches near t = 0 (0 if none)
    image_patches: int  # how many patches the image-space loss saw


class Preview(NamedTuple):
    """Rows of a sample grid, each (B, 3, H, W) float in [0, 1] (masks repeated to 3 channels)."""

    given: torch.Tensor  # the masked albedo the model saw
    keep: torch.Tensor  # the keep mask
    prediction: torch.Tensor  # the sample
    truth: torch.Tensor  # the ground truth, black where unknown


def build_model(config: ModelConfig) -> nn.Module:
    """The backbone named by `config.backbone`, freshly initialised (SD: from its local folder)."""
    if config.backbone == "sd":
        from stages.model.sd_backbone import SDBackbone

        return SDBackbone.from_local(config)
    from stages.model.unet import PatchUNet

    return PatchUNet(config)


def make_optimizer(model: nn.Module, settings: TrainSettings) -> torch.optim.AdamW:
    """AdamW over the trainable parameters (frozen encoders excluded)."""
    params = [p for p in model.parameters() if p.requires_grad]
    return torch.optim.AdamW(
        params, lr=settings.lr, betas=settings.betas, weight_decay=settings.weight_decay
    )


def make_image_loss(
    lpips_weights: str | Path | None, device: str | torch.device = "cpu"
) -> ImageLoss:
    """The image-space loss: LPIPS from a local weights file (layout: `lpips.py`) when one is
    named, else the weight-free `structural_loss`."""
    if lpips_weights is None:
        return structural_loss
    from stages.model.lpips import LPIPS

    return LPIPS.from_safetensors(lpips_weights).to(device)


def step_generator(seed: int, step: int) -> torch.Generator:
    """A CPU generator that is a function of (seed, step) only, so a resumed run draws exactly
    what an uninterrupted one would."""
    digest = hashlib.sha256(f"gloss-train/{int(seed)}/{int(step)}".encode()).digest()
    return torch.Generator().manual_seed(int.from_bytes(digest[:8], "little") >> 1)


def compute_losses(
    model: Denoiser,
    batch: PatchBatch,
    objective: Objective,
    generator: torch.Generator,
    settings: TrainSettings,
    image_loss: ImageLoss = structural_loss,
    augment: bool = True,
) -> StepLosses:
    """Sample the colour transform, t, masks and noise from `generator` and compute the losses
    of one batch (`augment=False`: no colour transform, for validation).

    The model sees keep = known x (1 - hidden); the loss covers every known pixel (hidden or
    not), min-pooled to the diffusion resolution.
    """
    device = batch.albedo.device
    b = batch.batch_size
    # 1. Colour transform, one time per patch, hidden masks, then the noise (one generator).
    if augment:
        batch = colour_augment(batch, generator, settings.colour)
    t = objective.training_times(b, generator)
    hidden = sample_hidden_masks(b, batch.albedo.shape[-1], generator, settings.masks)
    conditions = make_conditions(batch, batch.known * (1.0 - hidden.to(device)))
    with torch.no_grad():
        z0 = model.encode(clean_target(batch))
    eps = torch.randn(z0.shape, generator=generator).to(device)
    # 2. The noisy input and the objective's target.
    z_t = objective.add_noise(z0, eps, t)
    target = objective.loss_target(z0, eps, t)
    # 3. Predict and compare on known pixels.
    times = network_time(t, z_t)
    with _autocast(device, settings.precision):
        output = model(z_t, times, model.encode_conditions(conditions))
    output = output.float()
    target_loss = masked_mse(output, target, batch.known)
    # 4. Image-space loss on the predicted x0 of the patches near t = 0.
    near = (times < settings.image_loss_max_t).cpu()
    image = output.new_zeros(())
    if settings.image_loss_weight > 0 and bool(near.any()):
        x0 = objective.predict(z_t[near], output[near], t[near]).x0
        predicted = (model.decode(x0) + 1.0) / 2.0  # no clamp: keep gradients at the bounds
        image = image_loss(predicted, batch.albedo[near], batch.known[near])
    total = target_loss + settings.image_loss_weight * image
    return StepLosses(total, target_loss, image, int(near.sum()))


def training_step(
    model: Denoiser,
    optimizer: torch.optim.Optimizer,
    ema: EMA,
    batch: PatchBatch,
    objective: Objective,
    generator: torch.Generator,
    settings: TrainSettings,
    image_loss: ImageLoss = structural_loss,
) -> dict[str, float]:
    """One optimisation step: losses, backward, clipped AdamW update, EMA update.

    returns {"loss", "target_loss", "image_loss", "image_patches", "grad_norm"} as floats
    """
    model.train()
    optimizer.zero_grad(set_to_none=True)
    losses = compute_losses(model, batch, objective, generator, settings, image_loss)
    losses.total.backward()
    params = [p for p in model.parameters() if p.requires_grad]
    grad_norm = torch.nn.utils.clip_grad_norm_(params, settings.grad_clip)
    optimizer.step()
    ema.update(model)
    return {
        "loss": float(losses.total.detach()),
        "target_loss": float(losses.target_loss.detach()),
        "image_loss": float(losses.image_loss.detach()),
        "image_patches": float(losses.image_patches),
        "grad_norm": float(grad_norm),
    }


@torch.no_grad()
def validate(
    model: Denoiser,
    batches: Iterable[PatchBatch],
    objective: Objective,
    settings: TrainSettings,
    image_loss: ImageLoss = structural_loss,
    seed: int = 0,
) -> dict[str, float]:
    """Mean losses over `batches` (each batch weighs the same), without colour augmentation.
    Batch i draws from step_generator(seed, i), so calls at different training steps see the
    same t, masks and noise and their losses are comparable. Run it on the raw model and again
    inside `with ema.applied(model):` for the averaged weights.

    returns {"loss", "target_loss", "batches"}
    """
    model.eval()
    totals, target_losses = [], []
    for i, batch in enumerate(batches):
        losses = compute_losses(
            model, batch, objective, step_generator(seed, i), settings, image_loss, augment=False
        )
        totals.append(float(losses.total))
        target_losses.append(float(losses.target_loss))
    if not totals:
        raise ValueError("validate got no batches: pass at least one eval PatchBatch")
    return {
        "loss": sum(totals) / len(totals),
        "target_loss": sum(target_losses) / len(target_losses),
        "batches": float(len(totals)),
    }


@torch.no_grad()
def preview(
    model: Denoiser,
    batch: PatchBatch,
    objective: Objective,
    generator: torch.Generator,
    settings: TrainSettings,
    steps: int = 20,
) -> Preview:
    """Hide parts of each patch with the training mask mixture and inpaint all patches jointly
    with the objective's sampler: the rows of the train stage's sample grid."""
    model.eval()
    device = batch.albedo.device
    hidden = sample_hidden_masks(
        batch.batch_size, batch.albedo.shape[-1], generator, settings.masks
    )
    keep = batch.known * (1.0 - hidden.to(device))
    conditions = make_conditions(batch, keep)
    result = sample(model, conditions, objective, generator, steps=steps)
    return Preview(
        given=to_albedo(conditions.masked_albedo) * batch.coverage,
        keep=keep.expand(-1, 3, -1, -1),
        prediction=result.albedo,
        truth=batch.albedo * batch.known,
    )


def _autocast(device: torch.device, precision: str) -> AbstractContextManager:
    """bf16 autocast of the forward pass, or nothing for fp32."""
    if precision not in ("fp32", "bf16"):
        raise ValueError(f"precision must be 'fp32' or 'bf16', got {precision!r}")
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16")
