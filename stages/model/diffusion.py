"""The diffusion objective: DDPM v-prediction and DDIM sampling (paper appendix C).

The schedule is Stable Diffusion 2.1's scaled-linear one (`schedule.scaled_linear_schedule`),
by default rescaled to zero terminal SNR (Lin, Liu, Li and Yang 2024, "Common diffusion noise
schedules and sample steps are flawed"): SD's schedule ends at bar(alpha)_T ~ 0.0047, and in pixel
space a 32^2 patch's mean colour is readable from z_T (the mean of 1024 noise pixels is ~0.03
standard deviations), so training teaches the model to take colour from z_T, which the pure
noise of inference does not carry. With zero terminal SNR z_T is pure noise in training too.

Times: t = k / T for the 1-based timesteps k = 1..T of the schedule (t = 0: clean). Names and
symbols (DDIM, Song et al. 2021, eq. 12 in the v-parameterisation):
    a_t, a_next  bar(alpha) at this and the next (less noisy) timestep; bar(alpha)_0 = 1
    v            network output, v = sqrt(a_t) eps - sqrt(1 - a_t) x0
    x0, eps      sqrt(a_t) z_t - sqrt(1 - a_t) v,  sqrt(1 - a_t) z_t + sqrt(a_t) v
    sigma        eta sqrt((1 - a_next) / (1 - a_t)) sqrt(1 - a_t / a_next)
    z_next       sqrt(a_next) x0 + sqrt(1 - a_next - sigma^2) eps + sigma noise
"""

from __future__ import annotations

from typing import Any

import torch

from stages.model.objective import Prediction, broadcast_time
from stages.model.schedule import NoiseSchedule, rescale_zero_terminal_snr, scaled_linear_schedule


class Diffusion:
    """v-prediction diffusion over a scaled-linear schedule.

    num_timesteps, beta_min, beta_max : the scaled-linear schedule (SD 2.1: 1000, 8.5e-4, 1.2e-2)
    zero_terminal_snr                 : rescale it so bar(alpha)_T = 0
    """

    name = "diffusion"
    sampling_defaults = (20, 8, 2)  # the paper's: 20 steps, 8 synchronised, re-noise 18

    def __init__(
        self,
        num_timesteps: int = 1000,
        beta_min: float = 8.5e-4,
        beta_max: float = 1.2e-2,
        zero_terminal_snr: bool = True,
    ) -> None:
        schedule = scaled_linear_schedule(num_timesteps, beta_min, beta_max)
        self.schedule: NoiseSchedule = (
            rescale_zero_terminal_snr(schedule) if zero_terminal_snr else schedule
        )
        self.settings = {"num_timesteps": num_timesteps, "beta_min": beta_min,
                         "beta_max": beta_max, "zero_terminal_snr": zero_terminal_snr}
        self.clean_time = 1.0 / num_timesteps

    def training_times(self, count: int, generator: torch.Generator) -> torch.Tensor:
        """k ~ U{1..T} per patch, as t = k / T."""
        k = torch.randint(1, self.schedule.num_timesteps + 1, (count,), generator=generator)
        return k.double() / self.schedule.num_timesteps

    def add_noise(self, x0, eps, t):
        a, s = self._coefficients(t, x0)
        return a * x0 + s * eps

    def loss_target(self, x0, eps, t):
        a, s = self._coefficients(t, x0)
        return a * eps - s * x0

    def predict(self, z_t, output, t):
        a, s = self._coefficients(t, z_t)
        return Prediction(a * z_t - s * output, s * z_t + a * output)

    def with_x0(self, z_t, x0, t):
        a, s = self._coefficients(t, z_t)
        if bool((s == 0).any()):
            raise ValueError("with_x0 needs t > 0: at t = 0 there is no noise to recover")
        return Prediction(x0, (z_t - a * x0) / s)

    def sampling_times(self, steps: int) -> list[float]:
        """DDIM's "trailing" spacing: T = 1000, steps = 4 gives k = [1000, 750, 500, 250]."""
        n = self.schedule.num_timesteps
        if not 1 <= steps <= n:
            raise ValueError(f"steps must be in 1..{n}, got {steps}")
        return [round(n - i * n / steps) / n for i in range(steps)]

    def step(self, prediction, t, t_next, noise, eta):
        a_t = float(self.schedule.alpha_bars[self._index(t)])
        a_next = float(self.schedule.alpha_bars[self._index(t_next)])
        sigma = eta * ((1 - a_next) / max(1 - a_t, 1e-12) * (1 - a_t / a_next)) ** 0.5
        z = a_next**0.5 * prediction.x0 + max(1 - a_next - sigma**2, 0.0) ** 0.5 * prediction.eps
        return z + sigma * noise if sigma > 0 else z

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, **self.settings}

    def _index(self, t: float) -> int:
        return round(float(t) * self.schedule.num_timesteps)

    def _coefficients(self, t, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """sqrt(bar(alpha)), sqrt(1 - bar(alpha)) at times t, shaped to broadcast against
        `like`, in its dtype and on its device."""
        k = torch.round(broadcast_time(t, like) * self.schedule.num_timesteps).long()
        ab = self.schedule.alpha_bars[k]
        return (ab.sqrt().to(like.device, like.dtype),
                (1.0 - ab).sqrt().to(like.device, like.dtype))
