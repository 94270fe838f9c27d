"""The train stage's pieces that do no file I/O: model and optimizer set-up, one training step,
validation and a preview, each a plain function the stage's outer loop calls:

    model = build_model(config)
    optimizer, ema = make_optimizer(model, settings), EMA(model, settings.ema_decay)
    for step in range(start, steps):
        generator = step_generator(seed, step)           # everything random in this step
        batch = <pick the step's batch with generator>   # so the batch is f(seed, step) too
        logs = training_step(model, optimizer, ema, batch, schedule, generator, settings)

A training step draws, in this order and all from its generator: one timestep per patch
t ~ U{1..T} (patches of a batch are at different noise levels, which is what lets clean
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

from stages.model.batch import PatchBatch, clean_target, make_conditions, to_albedo
from stages.model.config import ModelConfig
from stages.model.denoiser import Denoiser
from stages.model.ema import EMA
from stages.model.losses import masked_v_loss, structural_loss
from stages.model.masks import MaskMixture, sample_hidden_masks
from stages.model.sampler import ddim_sample
from stages.model.schedule import NoiseSchedule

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
    image_loss_max_t: int = 10  # image-space loss on patches with t < this (paper: t < 10)
    masks: MaskMixture = field(default_factory=MaskMixture)  # training mask mixture
    precision: Literal["fp32", "bf16"] = "fp32"  # autocast dtype of the model's forward pass


class StepLosses(NamedTuple):
    """Losses of one batch (scalar tensors; `total` carries the graph)."""

    total: torch.Tensor  # v_loss + image_loss_weight * image_loss
    v_loss: torch.Tensor  # masked v-prediction MSE over known pixels
    image_loss: torch.Tensor  # image-space loss over patches with t < image_loss_max_t (0 if none)
    image_patches: int  # how many patches the image-space loss saw


class Preview(NamedTuple):
    """Rows of a sample grid, each (B, 3, H, W) float in [0, 1] (masks repeated to 3 channels)."""

    given: torch.Tensor  # the masked albedo the model saw
    keep: torch.Tensor  # the keep mask
    prediction: torch.Tensor  # the DDIM sample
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
    schedule: NoiseSchedule,
    generator: torch.Generator,
    settings: TrainSettings,
    image_loss: ImageLoss = structural_loss,
) -> StepLosses:
    """Sample t, masks and noise from `generator` and compute the losses of one batch.

    The model sees keep = known x (1 - hidden); the v-loss covers every known pixel (hidden or
    not), min-pooled to the diffusion resolution.
    """
    device = batch.albedo.device
    b = batch.batch_size
    # 1. One timestep per patch, hidden masks, then the noise (this order, one generator).
    t = torch.randint(1, schedule.num_timesteps + 1, (b,), generator=generator).to(device)
    hidden = sample_hidden_masks(b, batch.albedo.shape[-1], generator, settings.masks)
    conditions = make_conditions(batch, batch.known * (1.0 - hidden.to(device)))
    with torch.no_grad():
        z0 = model.encode(clean_target(batch))
    eps = torch.randn(z0.shape, generator=generator).to(device)
    # 2. Forward diffusion and the v target.
    z_t = schedule.add_noise(z0, eps, t)
    target = schedule.v_target(z0, eps, t)
    # 3. Predict v and compare on known pixels.
    with _autocast(device, settings.precision):
        v = model(z_t, t, model.encode_conditions(conditions))
    v = v.float()
    v_loss = masked_v_loss(v, target, batch.known)
    # 4. Image-space loss on the predicted x0 of the patches near t = 0.
    near = t < settings.image_loss_max_t
    image = v.new_zeros(())
    if settings.image_loss_weight > 0 and bool(near.any()):
        x0 = schedule.x0_from_v(z_t[near], v[near], t[near])
        predicted = (model.decode(x0) + 1.0) / 2.0  # no clamp: keep gradients at the bounds
        image = image_loss(predicted, batch.albedo[near], batch.known[near])
    total = v_loss + settings.image_loss_weight * image
    return StepLosses(total, v_loss, image, int(near.sum()))


def training_step(
    model: Denoiser,
    optimizer: torch.optim.Optimizer,
    ema: EMA,
    batch: PatchBatch,
    schedule: NoiseSchedule,
    generator: torch.Generator,
    settings: TrainSettings,
    image_loss: ImageLoss = structural_loss,
) -> dict[str, float]:
    """One optimisation step: losses, backward, clipped AdamW update, EMA update.

    returns {"loss", "v_loss", "image_loss", "image_patches", "grad_norm"} as floats
    """
    model.train()
    optimizer.zero_grad(set_to_none=True)
    losses = compute_losses(model, batch, schedule, generator, settings, image_loss)
    losses.total.backward()
    params = [p for p in model.parameters() if p.requires_grad]
    grad_norm = torch.nn.utils.clip_grad_norm_(params, settings.grad_clip)
    optimizer.step()
    ema.update(model)
    return {
        "loss": float(losses.total.detach()),
        "v_loss": float(losses.v_loss.detach()),
        "image_loss": float(losses.image_loss.detach()),
        "image_patches": float(losses.image_patches),
        "grad_norm": float(grad_norm),
    }


@torch.no_grad()
def validate(
    model: Denoiser,
    batches: Iterable[PatchBatch],
    schedule: NoiseSchedule,
    settings: TrainSettings,
    image_loss: ImageLoss = structural_loss,
    seed: int = 0,
) -> dict[str, float]:
    """Mean losses over `batches` (each batch weighs the same). Batch i draws from
    step_generator(seed, i), so calls at different training steps see the same t, masks and
    noise and their losses are comparable. Run it on the raw model and again inside
    `with ema.applied(model):` for the averaged weights.

    returns {"loss", "v_loss", "batches"}
    """
    model.eval()
    totals, v_losses = [], []
    for i, batch in enumerate(batches):
        losses = compute_losses(
            model, batch, schedule, step_generator(seed, i), settings, image_loss
        )
        totals.append(float(losses.total))
        v_losses.append(float(losses.v_loss))
    if not totals:
        raise ValueError("validate got no batches: pass at least one eval PatchBatch")
    return {
        "loss": sum(totals) / len(totals),
        "v_loss": sum(v_losses) / len(v_losses),
        "batches": float(len(totals)),
    }


@torch.no_grad()
def preview(
    model: Denoiser,
    batch: PatchBatch,
    schedule: NoiseSchedule,
    generator: torch.Generator,
    settings: TrainSettings,
    steps: int = 20,
) -> Preview:
    """Hide parts of each patch with the training mask mixture and inpaint all patches jointly
    with DDIM: the rows of the train stage's sample grid."""
    model.eval()
    device = batch.albedo.device
    hidden = sample_hidden_masks(
        batch.batch_size, batch.albedo.shape[-1], generator, settings.masks
    )
    keep = batch.known * (1.0 - hidden.to(device))
    conditions = make_conditions(batch, keep)
    sample = ddim_sample(model, conditions, schedule, generator, steps=steps)
    return Preview(
        given=to_albedo(conditions.masked_albedo) * batch.coverage,
        keep=keep.expand(-1, 3, -1, -1),
        prediction=sample.albedo,
        truth=batch.albedo * batch.known,
    )


def _autocast(device: torch.device, precision: str) -> AbstractContextManager:
    """bf16 autocast of the forward pass, or nothing for fp32."""
    if precision not in ("fp32", "bf16"):
        raise ValueError(f"precision must be 'fp32' or 'bf16', got {precision!r}")
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16")
