"""DDIM sampling (Song et al. 2021) of `G_M` over a batch of target and reference patches.

Target patches are denoised; reference patches stay clean: they are given fully known
(keep = 1 wherever they are covered) and enter every step as their own albedo at the least-noisy
training timestep t = 1, so they are inside the training distribution (each patch of a training
batch has its own t). Only targets come back. Two hooks serve the applications:
- `x0_hook(step, t, x0)` sees the targets' predicted x0 (images, model space) at every step and
  may return a replacement (synchronised diffusion: predictions fused across cameras in UV space
  and re-rendered); the noise estimate is then made consistent with it before the update.
- `z_t` and `start_step` resume from a given noisy sample (re-noise-and-finish): make it with
  `schedule.add_noise(model.encode(x0), noise, ddim_timesteps(T, steps)[start_step])`.

Names and the paper's symbols (DDIM eq. 12 in the v-parameterisation of appendix C):
    t, t_prev    tau_i, tau_{i-1}: this and the next, less noisy, timestep (0 after the last)
    a_t, a_prev  bar(alpha)_t, bar(alpha)_{t_prev}            (bar(alpha)_0 = 1: clean)
    z_t          z_{tau_i}, the noisy targets in diffusion space
    v            v_theta(z_t, t), the model output
    x0           predicted z_0 = sqrt(a_t) z_t - sqrt(1 - a_t) v
    eps          predicted epsilon = sqrt(1 - a_t) z_t + sqrt(a_t) v
    sigma        eta sqrt((1 - a_prev) / (1 - a_t)) sqrt(1 - a_t / a_prev)
    z_prev       sqrt(a_prev) x0 + sqrt(1 - a_prev - sigma^2) eps + sigma noise
All noise is drawn on the CPU from the `torch.Generator` passed in and then moved to the device,
so a seed gives the same samples on every device.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import torch

from stages.model.batch import Conditions, to_albedo
from stages.model.denoiser import Denoiser
from stages.model.losses import min_pool
from stages.model.schedule import NoiseSchedule

X0Hook = Callable[[int, int, torch.Tensor], torch.Tensor | None]
"""(step index, t, predicted x0 (n_targets, 3, H, W) model space) -> replacement or None."""


class SampleResult(NamedTuple):
    """Sampled targets.

    albedo : (n_targets, 3, H, W) float32 in [0, 1]
    z0     : (n_targets, c, h, w) the final sample in diffusion space (model space for pixels)
    """

    albedo: torch.Tensor
    z0: torch.Tensor


def ddim_timesteps(num_timesteps: int, steps: int) -> list[int]:
    """Descending 1-based timesteps of a `steps`-step DDIM run, evenly spaced and ending at the
    top ("trailing" spacing): T = 1000, steps = 4 gives [1000, 750, 500, 250]."""
    if not 1 <= steps <= num_timesteps:
        raise ValueError(f"steps must be in 1..{num_timesteps}, got {steps}")
    return [round(num_timesteps - i * num_timesteps / steps) for i in range(steps)]


@torch.no_grad()
def ddim_sample(
    model: Denoiser,
    conditions: Conditions,
    schedule: NoiseSchedule,
    generator: torch.Generator,
    *,
    steps: int = 20,
    eta: float = 0.0,
    targets: torch.Tensor | None = None,
    x0_hook: X0Hook | None = None,
    z_t: torch.Tensor | None = None,
    start_step: int = 0,
    stop_step: int | None = None,
    anchor_known: bool = False,
) -> SampleResult:
    """Denoise the target patches of one batch.

    conditions : the whole batch (targets and references), from `batch.make_conditions`
    generator  : CPU torch.Generator, the only source of randomness
    steps, eta : DDIM steps over 1..T and stochasticity (0 = deterministic DDIM, 1 = DDPM-like)
    targets    : (B,) bool, patches to denoise (default all); the others are clean references
    x0_hook    : see the module docstring
    z_t        : (n_targets, c, h, w) noisy targets at ddim_timesteps(T, steps)[start_step];
                 default pure noise (then start_step must be 0)
    start_step : index of the first DDIM step to run (re-noise-and-finish)
    stop_step  : stop before this step index and return the last predicted x0 (after the
                 hook) instead of a sample: the synchronised phase of the applications
    anchor_known : replace the predicted x0 by the given albedo on the targets' kept pixels
                 (masks min-pooled to the diffusion resolution) before each update, so the
                 sample cannot drift away from what is known (RePaint-style anchoring; it keeps
                 a weakly trained model's colours on the known region's)
    """
    b = conditions.batch_size
    device = conditions.keep.device
    targets = torch.ones(b, dtype=torch.bool) if targets is None else torch.as_tensor(targets)
    if targets.shape != (b,) or targets.dtype != torch.bool or not bool(targets.any()):
        raise ValueError(
            f"targets must be a (B,) = ({b},) bool mask with at least one True, got "
            f"{tuple(targets.shape)} {targets.dtype}"
        )
    targets = targets.to(device)
    timesteps = ddim_timesteps(schedule.num_timesteps, steps)
    if not 0 <= start_step < steps:
        raise ValueError(f"start_step must be in 0..{steps - 1}, got {start_step}")
    if z_t is None and start_step:
        raise ValueError(
            "start_step > 0 needs z_t, the targets noised to that step: "
            "schedule.add_noise(model.encode(x0), noise, ddim_timesteps(T, steps)[start_step])"
        )

    # 1. Encode the conditions once; the references' clean albedo becomes their fixed input.
    encoded = model.encode_conditions(conditions)
    references = ~targets
    z_given = model.encode(conditions.masked_albedo)
    z_ref = z_given[references]  # whole batch: never empty
    kept = min_pool(conditions.keep[targets], model.latent_scale) > 0.5 if anchor_known else None
    z_ref = schedule.add_noise(z_ref, _noise(z_ref.shape, generator, device), 1)
    n = int(targets.sum())
    h, w = (s // model.latent_scale for s in conditions.keep.shape[-2:])
    shape = (n, model.latent_channels, h, w)

    # 2. Start from pure noise z_T, or from the given z_t.
    if z_t is None:
        z_t = _noise(shape, generator, device)
    elif tuple(z_t.shape) != shape:
        raise ValueError(f"z_t must be (n_targets, c, h, w) = {shape}, got {tuple(z_t.shape)}")

    if stop_step is not None and not start_step < stop_step <= steps:
        raise ValueError(f"stop_step must be in {start_step + 1}..{steps}, got {stop_step}")
    for i in range(start_step, steps if stop_step is None else stop_step):
        t = timesteps[i]
        t_prev = timesteps[i + 1] if i + 1 < steps else 0
        # 3. Predict v for the whole batch; references sit at t = 1.
        z_in = torch.empty((b, *shape[1:]), dtype=z_t.dtype, device=device)
        z_in[targets], z_in[references] = z_t, z_ref
        t_in = torch.where(targets, t, 1).to(torch.int64)
        v = model(z_in, t_in, encoded)[targets]
        # 4. Predicted clean sample (anchored to the known pixels) and noise.
        x0 = schedule.x0_from_v(z_t, v, t)
        eps = schedule.eps_from_v(z_t, v, t)
        if kept is not None:
            x0 = torch.where(kept, z_given[targets], x0)
            eps = schedule.eps_from_x0(z_t, x0, t)
        # 5. Let the application replace x0 (synchronised diffusion); keep eps consistent.
        if x0_hook is not None:
            replaced = x0_hook(i, t, model.decode(x0))
            if replaced is not None:
                x0 = model.encode(replaced.to(device, x0.dtype))
                eps = schedule.eps_from_x0(z_t, x0, t)
        # 6. The DDIM update z_t -> z_prev.
        a_t, a_prev = float(schedule.alpha_bars[t]), float(schedule.alpha_bars[t_prev])
        sigma = eta * ((1 - a_prev) / (1 - a_t) * (1 - a_t / a_prev)) ** 0.5
        z_t = a_prev**0.5 * x0 + max(1 - a_prev - sigma**2, 0.0) ** 0.5 * eps
        if sigma > 0:
            z_t = z_t + sigma * _noise(shape, generator, device)

    # 7. After the last step t_prev = 0, so z_t is the clean sample; an early stop returns the
    #    last (possibly replaced) clean prediction.
    if stop_step is not None and stop_step < steps:
        return SampleResult(albedo=to_albedo(model.decode(x0)), z0=x0)
    return SampleResult(albedo=to_albedo(model.decode(z_t)), z0=z_t)


def _noise(
    shape: tuple[int, ...], generator: torch.Generator, device: torch.device
) -> torch.Tensor:
    """Standard normal noise drawn on the CPU from `generator`, moved to `device`."""
    return torch.randn(shape, generator=generator).to(device)
