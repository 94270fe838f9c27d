"""The scaled-linear DDPM noise schedule and the v-parameterisation (paper appendix C).

Index convention: the paper's timesteps are 1-based, t = 1..T. Every per-timestep tensor here has
length T + 1 and is indexed by that t directly; entry 0 stands for the clean data (beta_0 = 0,
alpha_bar_0 = 1), which the DDIM sampler uses as the timestep after its last step.

Variable names and the paper's symbols:
    betas[t]       beta_t = (sqrt(beta_min) + (t - 1) / (T - 1) (sqrt(beta_max) - sqrt(beta_min)))^2
    alphas[t]      alpha_t = 1 - beta_t
    alpha_bars[t]  bar(alpha)_t = prod_{s = 1..t} alpha_s
    x0             z_0, the clean sample (albedo in model space 2 rho - 1, or its latent)
    eps            epsilon ~ N(0, I)
    z_t            z_t = sqrt(bar(alpha)_t) z_0 + sqrt(1 - bar(alpha)_t) epsilon
    v              v_t = sqrt(bar(alpha)_t) epsilon - sqrt(1 - bar(alpha)_t) z_0
Since sqrt(bar(alpha))^2 + sqrt(1 - bar(alpha))^2 = 1, z_0 = a z_t - s v and epsilon = s z_t + a v
with a = sqrt(bar(alpha)_t), s = sqrt(1 - bar(alpha)_t).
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

    def add_noise(self, x0: torch.Tensor, eps: torch.Tensor, t: torch.Tensor | int) -> torch.Tensor:
        """z_t = sqrt(bar(alpha)_t) x0 + sqrt(1 - bar(alpha)_t) eps.

        x0, eps : (B, C, H, W) float; t : (B,) int64 in 0..T, or one int for the whole batch.
        """
        a, s = self._coefficients(t, x0)
        return a * x0 + s * eps

    def v_target(self, x0: torch.Tensor, eps: torch.Tensor, t: torch.Tensor | int) -> torch.Tensor:
        """v_t = sqrt(bar(alpha)_t) eps - sqrt(1 - bar(alpha)_t) x0 (the model's target)."""
        a, s = self._coefficients(t, x0)
        return a * eps - s * x0

    def x0_from_v(self, z_t: torch.Tensor, v: torch.Tensor, t: torch.Tensor | int) -> torch.Tensor:
        """z_0 = sqrt(bar(alpha)_t) z_t - sqrt(1 - bar(alpha)_t) v."""
        a, s = self._coefficients(t, z_t)
        return a * z_t - s * v

    def eps_from_v(self, z_t: torch.Tensor, v: torch.Tensor, t: torch.Tensor | int) -> torch.Tensor:
        """epsilon = sqrt(1 - bar(alpha)_t) z_t + sqrt(bar(alpha)_t) v."""
        a, s = self._coefficients(t, z_t)
        return s * z_t + a * v

    def eps_from_x0(
        self, z_t: torch.Tensor, x0: torch.Tensor, t: torch.Tensor | int
    ) -> torch.Tensor:
        """epsilon = (z_t - sqrt(bar(alpha)_t) z_0) / sqrt(1 - bar(alpha)_t), for t >= 1 (the
        noise consistent with a replaced z_0, as synchronised diffusion needs)."""
        a, s = self._coefficients(t, z_t)
        if bool((s == 0).any()):
            raise ValueError("eps_from_x0 needs t >= 1: at t = 0 there is no noise to recover")
        return (z_t - a * x0) / s

    def _coefficients(
        self, t: torch.Tensor | int, like: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """sqrt(bar(alpha)_t), sqrt(1 - bar(alpha)_t) shaped to broadcast against `like`
        ((B, ...) with t of shape (B,) or a scalar), in its dtype and on its device."""
        t = torch.as_tensor(t, dtype=torch.int64).cpu()
        if t.ndim > 1 or (t.ndim == 1 and len(t) != len(like)):
            raise ValueError(
                f"t must be one int or (B,) = ({len(like)},) timesteps, got shape {tuple(t.shape)}"
            )
        if t.numel() and (int(t.min()) < 0 or int(t.max()) > self.num_timesteps):
            raise ValueError(
                f"timesteps must lie in 0..{self.num_timesteps} (1-based, 0 = clean), "
                f"got {int(t.min())}..{int(t.max())}"
            )
        ab = self.alpha_bars[t]
        shape = (-1,) + (1,) * (like.ndim - 1) if t.ndim else ()
        a = ab.sqrt().reshape(shape).to(like.device, like.dtype)
        s = (1.0 - ab).sqrt().reshape(shape).to(like.device, like.dtype)
        return a, s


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
