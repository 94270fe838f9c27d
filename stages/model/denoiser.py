"""The interface every backbone of `G_M` implements (small pixel UNet, SD 2.1 unCLIP).

Diffusion runs in a backbone's *diffusion space*: pixels for the small UNet, VAE latents for SD.
The training step and the sampler only use this interface:

    z0 = model.encode(x0)                       model-space images -> diffusion space
    encoded = model.encode_conditions(cond)     once per batch (frozen encoders only)
    out = model(z_t, t, encoded)                the objective's target (v, or x0), shape of z_t
    x = model.decode(z0)                        diffusion space -> model-space images

and `model.latent_scale` (pixel side / diffusion-space side) to min-pool masks to its resolution.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol

import torch

from stages.model.batch import Conditions
from stages.model.config import ModelConfig


class EncodedConditions(NamedTuple):
    """Conditions in a backbone's diffusion space.

    channels  : (B, c, h, w) float, concatenated after z_t along channels (layout:
                `ModelConfig.condition_channels`, each group encoded by the backbone)
    reference : (3, r, r) float in [-1, 1], the reference view at the global encoder's size
    """

    channels: torch.Tensor
    reference: torch.Tensor


class Denoiser(Protocol):
    """A denoising network over a batch of patches (see the module docstring)."""

    config: ModelConfig
    latent_channels: int  # channels of z_t
    latent_scale: int  # pixel side / diffusion-space side

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) model-space images -> (B, latent_channels, H / s, W / s)."""
        ...

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """Inverse of `encode` (exact for pixels, the VAE decoder for latents)."""
        ...

    def encode_conditions(self, conditions: Conditions) -> EncodedConditions:
        """Conditions at pixel resolution -> diffusion space (no trainable parameters)."""
        ...

    def __call__(
        self, z_t: torch.Tensor, t: torch.Tensor, conditions: EncodedConditions
    ) -> torch.Tensor:
        """z_t (B, latent_channels, h, w), t (B,) float network time (1000 x the objective's
        time, `objective.network_time`) -> the objective's target, the shape of z_t."""
        ...
