"""Training objectives of `G_M`: how a clean target is noised, what the network predicts, and one
sampler step. One module per objective, chosen by name (diffusers keeps one scheduler per file):

    diffusion       `diffusion.py`: DDPM v-prediction over the scaled-linear schedule rescaled
                    to zero terminal SNR, DDIM sampling (paper appendix C, Lin et al. 2024)
    flow            `flow.py`: rectified flow (Liu et al. 2023), x-prediction, Euler sampling
    posterior_flow  `posterior_flow.py`: a posterior-mean prediction, then a short flow from it
                    that adds detail (after Ohayon et al. 2025, "Posterior-Mean Rectified Flow")

The training loop and the samplers use only this interface and never branch on the objective:

    t = objective.training_times(B, generator)        # (B,) one time per patch
    z_t = objective.add_noise(x0, eps, t)             # the network's input
    loss = mse(model(z_t, network_time(t), c), objective.loss_target(x0, eps, t))
    ...
    for t, t_next in pairs(objective.sampling_times(steps) + [0]):
        p = objective.predict(z_t, model(z_t, network_time(t), c), t)   # (x0, eps) estimates
        z_t = objective.step(p, t, t_next, noise, eta)                  # t_next = 0: z_t = x0

Time convention: t in [0, 1]; 0 is clean data, 1 the start of sampling (pure noise, or the
posterior-mean stage). Sampling starts from `add_noise(0, noise, sampling_times(steps)[0])`.
The network sees `network_time(t)` = 1000 t, so its sinusoidal embedding covers the same range
for every objective. Clean reference patches enter a batch at `clean_time`, the least-noisy
training time, so they are inside the training distribution.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Protocol

import torch

NETWORK_TIME_SCALE = 1000.0
OBJECTIVES = ("diffusion", "flow", "posterior_flow")


class Prediction(NamedTuple):
    """The network's output read as estimates of the clean sample and of the noise.

    x0  : (B, C, H, W) predicted clean sample (diffusion space)
    eps : (B, C, H, W) the noise consistent with x0 and z_t
    """

    x0: torch.Tensor
    eps: torch.Tensor


class Objective(Protocol):
    """What `training.compute_losses` and `sampler.sample` need of an objective."""

    name: str
    clean_time: float  # time at which clean references enter a batch
    # (steps, sync_steps, step index of the re-noised finish) of fill and completion unless
    # told otherwise
    sampling_defaults: tuple[int, int, int]

    def training_times(self, count: int, generator: torch.Generator) -> torch.Tensor:
        """(count,) float64 times in (0, 1], drawn from `generator` (CPU)."""
        ...

    def add_noise(
        self, x0: torch.Tensor, eps: torch.Tensor, t: torch.Tensor | float
    ) -> torch.Tensor:
        """z_t from the clean sample and the noise; t (B,) or one float."""
        ...

    def loss_target(
        self, x0: torch.Tensor, eps: torch.Tensor, t: torch.Tensor | float
    ) -> torch.Tensor:
        """What the network output is compared with (masked MSE)."""
        ...

    def predict(
        self, z_t: torch.Tensor, output: torch.Tensor, t: torch.Tensor | float
    ) -> Prediction:
        """The network output at z_t, t read as (x0, eps)."""
        ...

    def with_x0(self, z_t: torch.Tensor, x0: torch.Tensor, t: torch.Tensor | float) -> Prediction:
        """(x0, the noise consistent with it at z_t): after x0 was replaced (anchoring, fusion)."""
        ...

    def sampling_times(self, steps: int) -> list[float]:
        """Descending times of a `steps`-step sampler, all in (0, 1]."""
        ...

    def step(
        self, prediction: Prediction, t: float, t_next: float, noise: torch.Tensor, eta: float
    ) -> torch.Tensor:
        """One sampler step z_t -> z_{t_next} (t_next = 0 after the last step returns x0);
        `noise` is fresh standard noise, mixed in with weight `eta` (0: deterministic)."""
        ...

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready settings; `objective_from_dict` rebuilds the objective."""
        ...


def network_time(t: torch.Tensor | float, like: torch.Tensor) -> torch.Tensor:
    """The network's time input for times t: (B,) float32 on `like`'s device, 1000 t."""
    t = torch.as_tensor(t, dtype=torch.float64)
    if t.ndim == 0:
        t = t.expand(len(like))
    return (NETWORK_TIME_SCALE * t).to(like.device, torch.float32)


def make_objective(name: str, **settings: Any) -> Objective:
    """The objective called `name` with its settings (each module's class documents them)."""
    if name == "diffusion":
        from stages.model.diffusion import Diffusion

        return Diffusion(**settings)
    if name == "flow":
        from stages.model.flow import RectifiedFlow

        return RectifiedFlow(**settings)
    if name == "posterior_flow":
        from stages.model.posterior_flow import PosteriorFlow

        return PosteriorFlow(**settings)
    raise ValueError(f"objective must be one of {OBJECTIVES}, got {name!r}")


def objective_from_dict(data: dict[str, Any]) -> Objective:
    """Inverse of `Objective.to_dict` (what a model folder records)."""
    settings = dict(data)
    return make_objective(settings.pop("name"), **settings)


def broadcast_time(t: torch.Tensor | float, like: torch.Tensor) -> torch.Tensor:
    """Times shaped to broadcast against `like` ((B, ...)), float64 on the CPU checked to lie in
    [0, 1]: (B, 1, 1, 1) for (B,) times, a 0-d tensor for one float."""
    t = torch.as_tensor(t, dtype=torch.float64).cpu()
    if t.ndim > 1 or (t.ndim == 1 and len(t) != len(like)):
        raise ValueError(
            f"t must be one float or (B,) = ({len(like)},) times, got shape {tuple(t.shape)}"
        )
    if t.numel() and (float(t.min()) < 0.0 or float(t.max()) > 1.0):
        raise ValueError(
            f"times must lie in [0, 1], got {float(t.min()):.6g}..{float(t.max()):.6g}"
        )
    return t.reshape((-1,) + (1,) * (like.ndim - 1)) if t.ndim else t
