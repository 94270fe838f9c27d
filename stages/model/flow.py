"""The rectified-flow objective (Liu, Gong and Liu 2023, "Flow straight and fast"), the
alternative to diffusion that the official GLOSS code offers, with x-prediction.

The path from data to noise is a straight line, z_t = (1 - t) x0 + t eps, t in [0, 1]. The
network predicts the clean sample x0 directly ("x-prediction": Li and He 2025, "Back to basics:
let denoising generative models denoise", argue it suits pixel space), so the noise estimate is
eps = (z_t - (1 - t) x0) / t and an Euler step of the velocity eps - x0 from t to t_next is
exactly z_next = (1 - t_next) x0 + t_next eps: the same update as deterministic DDIM.

Training times follow SD3's logit-normal density (Esser et al. 2024), shifted towards noise by
`shift` (t -> shift t / (1 + (shift - 1) t)): the same noise level destroys less of a small patch
than of a large image, so small patch sizes may want shift > 1. Sampling times are a uniform grid
with the same shift.
"""

from __future__ import annotations

from typing import Any

import torch

from stages.model.objective import Prediction, broadcast_time


class RectifiedFlow:
    """Rectified flow with x-prediction.

    shift      : time shift towards noise (1: none)
    logit_mean : location of the logit-normal training-time density
    logit_std  : its scale
    """

    name = "flow"
    clean_time = 1e-3
    sampling_defaults = (20, 8, 2)  # as the paper's diffusion

    def __init__(self, shift: float = 1.0, logit_mean: float = 0.0, logit_std: float = 1.0):
        if not shift > 0 or not logit_std > 0:
            raise ValueError(f"shift and logit_std must be > 0, got {shift}, {logit_std}")
        self.shift, self.logit_mean, self.logit_std = float(shift), float(logit_mean), float(
            logit_std)

    def training_times(self, count: int, generator: torch.Generator) -> torch.Tensor:
        u = torch.randn(count, generator=generator, dtype=torch.float64)
        t = torch.sigmoid(self.logit_mean + self.logit_std * u)
        return self.shifted(t).clamp(self.clean_time, 1.0)

    def shifted(self, t: torch.Tensor) -> torch.Tensor:
        """t -> shift t / (1 + (shift - 1) t)."""
        return self.shift * t / (1.0 + (self.shift - 1.0) * t)

    def add_noise(self, x0, eps, t):
        t = broadcast_time(t, x0).to(x0.device, x0.dtype)
        return (1.0 - t) * x0 + t * eps

    def loss_target(self, x0, eps, t):
        return x0

    def predict(self, z_t, output, t):
        return self.with_x0(z_t, output, t)

    def with_x0(self, z_t, x0, t):
        t = broadcast_time(t, z_t)
        if bool((t == 0).any()):
            raise ValueError("with_x0 needs t > 0: at t = 0 there is no noise to recover")
        t = t.to(z_t.device, z_t.dtype)
        return Prediction(x0, (z_t - (1.0 - t) * x0) / t)

    def sampling_times(self, steps: int) -> list[float]:
        if steps < 1:
            raise ValueError(f"steps must be >= 1, got {steps}")
        grid = torch.linspace(1.0, 0.0, steps + 1, dtype=torch.float64)[:-1]
        return [float(t) for t in self.shifted(grid)]

    def step(self, prediction, t, t_next, noise, eta):
        eps = prediction.eps
        if eta > 0:
            eps = (1.0 - eta**2) ** 0.5 * eps + eta * noise
        return (1.0 - t_next) * prediction.x0 + t_next * eps

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "shift": self.shift, "logit_mean": self.logit_mean,
                "logit_std": self.logit_std}
