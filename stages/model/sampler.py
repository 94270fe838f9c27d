"""Sampling of `G_M` over a batch of target and reference patches, for any objective
(`stages/model/objective.py`: DDIM for diffusion, Euler for the flows).

Target patches are denoised; reference patches stay clean: they are given fully known
(keep = 1 wherever they are covered) and enter every step as their own albedo at the objective's
`clean_time`, the least-noisy training time, so they are inside the training distribution (each
patch of a training batch has its own t). Only targets come back. Two hooks serve the
applications:
- `x0_hook(step, t, x0)` sees the targets' predicted x0 (images, model space) at every step and
  may return a replacement (synchronised diffusion: predictions fused across cameras in UV space
  and re-rendered); the noise estimate is then made consistent with it before the update.
- `z_t` and `start_step` resume from a given noisy sample (re-noise-and-finish): make it with
  `objective.add_noise(model.encode(x0), noise, objective.sampling_times(steps)[start_step])`.

The loop, step i of `steps` (t = sampling_times(steps)[i], t_next the next time, 0 after the
last): the network predicts for the whole batch (references at clean_time); the objective reads
the targets' output as (x0, eps); x0 is anchored to the known pixels and handed to the hook;
`objective.step` moves z_t to t_next. All noise is drawn on the CPU from the `torch.Generator`
passed in and then moved to the device, so a seed gives the same samples on every device.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import torch

from stages.model.batch import Conditions, to_albedo
from stages.model.denoiser import Denoiser
from stages.model.losses import min_pool
from stages.model.objective import Objective, network_time

X0Hook = Callable[[int, float, torch.Tensor], torch.Tensor | None]
"""(step index, t, predicted x0 (n_targets, 3, H, W) model space) -> replacement or None."""


class SampleResult(NamedTuple):
    """Sampled targets.

    albedo : (n_targets, 3, H, W) float32 in [0, 1]
    z0     : (n_targets, c, h, w) the final sample in diffusion space (model space for pixels)
    """

    albedo: torch.Tensor
    z0: torch.Tensor


@torch.no_grad()
def sample(
    model: Denoiser,
    conditions: Conditions,
    objective: Objective,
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
    objective  : the objective the model was trained with (`folder.load_objective`)
    generator  : CPU torch.Generator, the only source of randomness
    steps, eta : sampler steps and stochasticity (0 = deterministic)
    targets    : (B,) bool, patches to denoise (default all); the others are clean references
    x0_hook    : see the module docstring
    z_t        : (n_targets, c, h, w) noisy targets at sampling_times(steps)[start_step];
                 default the objective's start (pure noise; then start_step must be 0)
    start_step : index of the first step to run (re-noise-and-finish)
    stop_step  : stop before this step index and return the last predicted x0 (after the
                 hook) instead of a sample: the synchronised phase of the applications
    anchor_known : replace the predicted x0 by the given albedo on the targets' kept pixels
                 (masks min-pooled to the diffusion resolution) before each update, so the
                 sample cannot drift away from what is known (RePaint-style anchoring)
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
    times = objective.sampling_times(steps)
    if not 0 <= start_step < steps:
        raise ValueError(f"start_step must be in 0..{steps - 1}, got {start_step}")
    if z_t is None and start_step:
        raise ValueError(
            "start_step > 0 needs z_t, the targets noised to that step: objective.add_noise("
            "model.encode(x0), noise, objective.sampling_times(steps)[start_step])"
        )
    if stop_step is not None and not start_step < stop_step <= steps:
        raise ValueError(f"stop_step must be in {start_step + 1}..{steps}, got {stop_step}")

    # 1. Encode the conditions once; the references' clean albedo becomes their fixed input.
    encoded = model.encode_conditions(conditions)
    references = ~targets
    z_given = model.encode(conditions.masked_albedo)
    z_ref = z_given[references]  # whole batch: never empty
    kept = min_pool(conditions.keep[targets], model.latent_scale) > 0.5 if anchor_known else None
    z_ref = objective.add_noise(z_ref, _noise(z_ref.shape, generator, device),
                                objective.clean_time)
    n = int(targets.sum())
    h, w = (s // model.latent_scale for s in conditions.keep.shape[-2:])
    shape = (n, model.latent_channels, h, w)

    # 2. Start from the objective's start, or from the given z_t.
    if z_t is None:
        z_t = objective.add_noise(torch.zeros(shape, device=device),
                                  _noise(shape, generator, device), times[0])
    elif tuple(z_t.shape) != shape:
        raise ValueError(f"z_t must be (n_targets, c, h, w) = {shape}, got {tuple(z_t.shape)}")
    t_in = torch.full((b,), objective.clean_time, dtype=torch.float64)

    for i in range(start_step, steps if stop_step is None else stop_step):
        t = times[i]
        t_next = times[i + 1] if i + 1 < steps else 0.0
        # 3. Predict for the whole batch; references sit at the clean time.
        z_in = torch.empty((b, *shape[1:]), dtype=z_t.dtype, device=device)
        z_in[targets], z_in[references] = z_t, z_ref
        t_in[targets.cpu()] = t
        output = model(z_in, network_time(t_in, z_in), encoded)[targets]
        # 4. Predicted clean sample (anchored to the known pixels) and noise.
        prediction = objective.predict(z_t, output, t)
        if kept is not None:
            prediction = objective.with_x0(
                z_t, torch.where(kept, z_given[targets], prediction.x0), t)
        # 5. Let the application replace x0 (synchronised diffusion); keep eps consistent.
        if x0_hook is not None:
            replaced = x0_hook(i, t, model.decode(prediction.x0))
            if replaced is not None:
                prediction = objective.with_x0(
                    z_t, model.encode(replaced.to(device, z_t.dtype)), t)
        # 6. The objective's update z_t -> z_{t_next}.
        z_t = objective.step(prediction, t, t_next, _noise(shape, generator, device), eta)

    # 7. After the last step t_next = 0, so z_t is the clean sample; an early stop returns the
    #    last (possibly replaced) clean prediction.
    if stop_step is not None and stop_step < steps:
        return SampleResult(albedo=to_albedo(model.decode(prediction.x0)), z0=prediction.x0)
    return SampleResult(albedo=to_albedo(model.decode(z_t)), z0=z_t)


def _noise(
    shape: tuple[int, ...], generator: torch.Generator, device: torch.device
) -> torch.Tensor:
    """Standard normal noise drawn on the CPU from `generator`, moved to `device`."""
    return torch.randn(shape, generator=generator).to(device)
