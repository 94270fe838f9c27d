"""Noise schedules of the diffusion objective (paper appendix C): Stable Diffusion 2.1's
scaled-linear schedule, and its rescaling to zero terminal SNR (Lin et al. 2024).
`diffusion.py` turns a schedule into noising, the v target and DDIM steps.

Index convention: the paper's timesteps are 1-based, t = 1..T. Every per-timestep tensor here has
length T + 1 and is indexed by that t directly; entry 0 stands for the clean data (beta_0 = 0,
alpha_bar_0 = 1), the timestep after a sampler's last step.

Variable names and the paper's symbols:
    betas[t]       beta_t = (sqrt(beta_min) + (t - 1) / (T - 1) (sqrt(beta_max) - sqrt(beta_min)))^2
    alphas[t]      alpha_t = 1 - beta_t
    alpha_bars[t]  bar(alpha)_t = prod_{s = 1..t} alpha_s
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True, eq=False)
class NoiseSchedule:
    """Per-timestep schedule values, indexed by the 1-based t (entry 0: clean data).

    betas      : (T + 1,) float64, betas[0] = 0
    alpha_bars : (T + 1,) float64, alpha_bars[0] = 1
    """

    betas: torch.Tensor
    alpha_bars: torch.Tensor

    @property
    def num_timesteps(self) -> int:
        """T, the largest timestep."""
        return len(self.betas) - 1

    @property
    def alphas(self) -> torch.Tensor:
        """(T + 1,) float64, alpha_t = 1 - beta_t."""
        return 1.0 - self.betas


def scaled_linear_schedule(
    num_timesteps: int = 1000, beta_min: float = 8.5e-4, beta_max: float = 1.2e-2
) -> NoiseSchedule:
    """The scaled-linear schedule of Stable Diffusion 2.1 (appendix C), in float64.

    Linear in sqrt(beta) from sqrt(beta_min) at t = 1 to sqrt(beta_max) at t = T.
    """
    if num_timesteps < 2:
        raise ValueError(f"num_timesteps must be >= 2, got {num_timesteps}")
    if not 0.0 < beta_min <= beta_max < 1.0:
        raise ValueError(
            f"need 0 < beta_min <= beta_max < 1, got beta_min={beta_min}, beta_max={beta_max}"
        )
    t = torch.arange(1, num_timesteps + 1, dtype=torch.float64)
    root_min, root_max = beta_min**0.5, beta_max**0.5
    betas = (root_min + (t - 1) / (num_timesteps - 1) * (root_max - root_min)) ** 2
    betas = torch.cat([torch.zeros(1, dtype=torch.float64), betas])
    return NoiseSchedule(betas=betas, alpha_bars=torch.cumprod(1.0 - betas, dim=0))


def rescale_zero_terminal_snr(schedule: NoiseSchedule) -> NoiseSchedule:
    """The schedule with sqrt(bar(alpha)) shifted and scaled so that bar(alpha)_T = 0 while
    bar(alpha)_1 is unchanged (Lin et al. 2024, algorithm 1): at t = T the sample is pure noise
    in training as at the start of sampling. beta_T becomes 1."""
    root = schedule.alpha_bars[1:].sqrt()
    first, last = float(root[0]), float(root[-1])
    root = (root - last) * first / (first - last)
    alpha_bars = torch.cat([torch.ones(1, dtype=torch.float64), root.square()])
    betas = torch.cat([torch.zeros(1, dtype=torch.float64), 1.0 - alpha_bars[1:] / alpha_bars[:-1]])
    return NoiseSchedule(betas=betas, alpha_bars=alpha_bars)
