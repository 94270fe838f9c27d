"""Appearance augmentation of training batches: one random colour transform for every patch of a
batch and its reference view.

A from-scratch model trained on a mesh's ~20-50 generated appearances memorises them and fills
holes with their average hue whatever the reference says. Transforming all colours of a batch
jointly (the patches' albedo and the reference view alike) keeps the batch self-consistent while
making its absolute colours unpredictable, so the only way to the right colours is the batch's
own references and kept pixels: what the model must do at inference, in context.

The transform, drawn per batch with probability `probability` (linear albedo in [0, 1]):
    rho' = clip(M rho + offset)
with M = P diag(gain) + mix, P a random permutation of the channels, gain per channel in
`gain`, mix a small random 3 x 3 matrix (entries within +-`mix`: hue shifts beyond channel
swaps), and offset per channel within +-`offset`; with probability `invert` the luminance order is
reversed (rho -> 1 - rho before the rest), a palette remap no channel gain can reach.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch

from stages.model.batch import PatchBatch


@dataclass(frozen=True)
class ColourAugment:
    """Ranges of the per-batch colour transform (see the module docstring)."""

    probability: float = 0.8  # share of batches transformed (0: off)
    gain: tuple[float, float] = (0.4, 1.6)  # per-channel gain range
    offset: float = 0.15  # per-channel offset within +-offset
    mix: float = 0.2  # off-permutation matrix entries within +-mix
    invert: float = 0.2  # probability of reversing the luminance order

    def __post_init__(self) -> None:
        low, high = self.gain
        if not 0.0 <= self.probability <= 1.0 or not 0.0 <= self.invert <= 1.0:
            raise ValueError(
                f"probability and invert must be in [0, 1], got {self.probability}, {self.invert}"
            )
        if not 0.0 < low <= high or self.offset < 0 or self.mix < 0:
            raise ValueError(
                f"need 0 < gain low <= high, offset >= 0, mix >= 0; got gain {self.gain}, "
                f"offset {self.offset}, mix {self.mix}"
            )


def colour_augment(
    batch: PatchBatch, generator: torch.Generator, settings: ColourAugment
) -> PatchBatch:
    """The batch with one colour transform applied to every patch's albedo and geometry prior and
    to the reference (unknown pixels stay 0). Draws a fixed number of values from `generator`
    whether or not the batch is transformed, so the draws after it do not depend on the outcome.
    """
    draws = torch.rand(17, generator=generator, dtype=torch.float64)
    perm = torch.randperm(3, generator=generator)
    if float(draws[0]) >= settings.probability:
        return batch
    low, high = settings.gain
    gain = low + (high - low) * draws[1:4]
    mix = settings.mix * (2.0 * draws[4:13].reshape(3, 3) - 1.0)
    offset = settings.offset * (2.0 * draws[13:16] - 1.0)
    matrix = (torch.eye(3, dtype=torch.float64)[perm] * gain[:, None] + mix).float()
    invert = float(draws[16]) < settings.invert

    def transform(rho: torch.Tensor, channel_dim: int) -> torch.Tensor:
        x = 1.0 - rho if invert else rho
        x = torch.movedim(x, channel_dim, -1) @ matrix.T.to(x.device) + offset.float().to(x.device)
        return torch.movedim(x, -1, channel_dim).clamp(0.0, 1.0)

    prior = None if batch.prior is None else transform(batch.prior, 1) * (batch.prior_weight > 0)
    return dataclasses.replace(batch, albedo=transform(batch.albedo, 1) * batch.known,
                               reference=transform(batch.reference, 0), prior=prior)
