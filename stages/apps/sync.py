"""Synchronised diffusion and re-noise-and-finish (paper 4.2, after Liu et al. 2024, SyncMVD).

Targets of one batch are denoised separately but describe one texture. For the first
`sync_steps` sampler steps every target's predicted x0 is back-projected into UV space, fused
across the targets by back-projection weight (texels already known keep their texture), and
rendered back into each target; the sampler then continues from the fused prediction
(`sampler.sample`'s x0_hook). The fused texture after the last synchronised step is globally
consistent but over-smoothed: it is rendered into every target, noised to the time of step
`steps - renoise_steps` (paper: 18 of 20) and denoised from there per camera (`sample`'s z_t and
start_step). When every step is synchronised (`sync_steps = steps`, e.g. the posterior-mean
prediction alone) the fused prediction is the result.

The paper's symbols: x0 is the predicted clean albedo, the fused texture is the "guidance
texture", tau_i the times of `objective.sampling_times(steps)`.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from stages.apps.coverage import TexelProjection
from stages.geometry.raycast import GBuffer
from stages.geometry.texture import render_materials, sample_image

if TYPE_CHECKING:
    import torch

    from stages.model.batch import Conditions
    from stages.model.denoiser import Denoiser
    from stages.model.objective import Objective

# A rendered pixel replaces the prediction only when all texels its lookup reads are defined.
_DEFINED = 1.0 - 1e-3


@dataclass(frozen=True)
class DiffusionSettings:
    """Sampling of fill and completion (the paper's diffusion: 20 steps, 8 synchronised,
    re-noise 18; `sampling_defaults` gives each objective's)."""

    steps: int = 20  # sampler steps
    sync_steps: int = 8  # first steps with predictions fused in UV space (0: no synchronisation)
    renoise_steps: int = 18  # steps run per camera after re-noising the fused texture
    eta: float = 0.0  # DDIM stochasticity (0: deterministic)
    anchor_known: bool = False  # hold the predicted x0 to the targets' known pixels each step

    def __post_init__(self) -> None:
        if self.steps < 1:
            raise ValueError(f"steps must be >= 1, got {self.steps}")
        if not 0 <= self.sync_steps <= self.steps:
            raise ValueError(
                f"sync_steps must be in 0..steps = 0..{self.steps}, got {self.sync_steps}"
            )
        if not 1 <= self.renoise_steps <= self.steps:
            raise ValueError(
                f"renoise_steps must be in 1..steps = 1..{self.steps}, got {self.renoise_steps}"
            )


def sampling_settings(
    objective: Objective,
    steps: int | None = None,
    sync_steps: int | None = None,
    renoise_steps: int | None = None,
    eta: float = 0.0,
    anchor_known: bool = False,
) -> DiffusionSettings:
    """Settings with every step count left None taken from the objective's
    `sampling_defaults`: steps as given, synchronised steps at most that, and the re-noised
    finish starting at the defaults' step index (the paper's 20 / 8 / 18 re-noises at step 2,
    so 10 steps re-noise 8)."""
    default_steps, default_sync, start = objective.sampling_defaults
    steps = default_steps if steps is None else steps
    sync = min(default_sync, steps) if sync_steps is None else sync_steps
    renoise = min(max(steps - start, 1), steps) if renoise_steps is None else renoise_steps
    return DiffusionSettings(steps, sync, renoise, eta, anchor_known)


class TexelValues(NamedTuple):
    """Patch images back-projected into texels and fused: weighted means over the patches that
    reach each texel.

    texels : (n,) int64 flat texel indices, ascending, unique
    colour : (n, C) float32 fused values
    weight : (n,) float32 summed weights (> 0)
    """

    texels: np.ndarray
    colour: np.ndarray
    weight: np.ndarray


def fuse_patches(images: np.ndarray, projections: Sequence[TexelProjection]) -> TexelValues:
    """Back-project and fuse patch images.

    images      : (B, H, W, C) float patch images (predicted albedo)
    projections : B texel projections of those patches' cameras
    """
    if len(images) != len(projections):
        raise ValueError(
            f"got {len(images)} images for {len(projections)} projections: pass one "
            "projection per patch"
        )
    texels = np.concatenate([p.texels for p in projections])
    channels = images.shape[-1]
    if len(texels) == 0:
        return TexelValues(texels, np.zeros((0, channels), np.float32), np.zeros(0, np.float32))
    values = np.concatenate(
        [sample_image(img, p.pixels) for img, p in zip(images, projections, strict=True)]
    )
    weights = np.concatenate([p.weight for p in projections]).astype(np.float64)
    unique, inverse = np.unique(texels, return_inverse=True)
    total = np.bincount(inverse, weights=weights, minlength=len(unique))
    colour = (
        np.stack(
            [
                np.bincount(inverse, weights=weights * values[:, k], minlength=len(unique))
                for k in range(channels)
            ],
            axis=1,
        )
        / np.maximum(total, 1e-30)[:, None]
    )
    return TexelValues(unique, colour.astype(np.float32), total.astype(np.float32))


class UVFusion:
    """Synchronisation of one batch's targets through UV space.

    projections : B texel projections of the targets' cameras
    gbuffers    : the B targets' geometry buffers
    texture     : (T, T, 3) float texture being completed
    known       : (T, T) float {0, 1}, its texels that stay as they are
    Calling it with predicted images (B, H, W, 3) in [0, 1] returns the fused texture rendered
    into each target, the target's own prediction where the fused texture does not reach;
    `seconds` adds up the wall time of the calls.
    """

    def __init__(
        self,
        projections: Sequence[TexelProjection],
        gbuffers: Sequence[GBuffer],
        texture: np.ndarray,
        known: np.ndarray,
    ) -> None:
        if len(projections) != len(gbuffers):
            raise ValueError(
                f"need one gbuffer per projection, got {len(gbuffers)} and {len(projections)}"
            )
        self.projections = list(projections)
        self.gbuffers = list(gbuffers)
        self.known = np.asarray(known, dtype=np.float32) > 0
        self.texture = np.where(self.known[..., None], texture, 0.0).astype(np.float32)
        self.seconds = 0.0

    def fused_texture(self, images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(texture (T, T, 3), defined (T, T) float {0, 1}): known texels, plus the fused
        predictions at the texels the targets reach."""
        values = fuse_patches(images, self.projections)
        t = self.texture.shape[0]
        texture = self.texture.reshape(t * t, -1).copy()
        defined = self.known.reshape(-1).copy()
        open_ = ~defined[values.texels]
        texture[values.texels[open_]] = values.colour[open_]
        defined[values.texels[open_]] = True
        return texture.reshape(self.texture.shape), defined.reshape(t, t).astype(np.float32)

    def __call__(self, images: np.ndarray) -> np.ndarray:
        start = time.perf_counter()
        texture, defined = self.fused_texture(images)
        out = np.array(images, dtype=np.float32, copy=True)
        for i, rendered in enumerate(render_materials(self.gbuffers, texture, defined)):
            take = rendered.alpha >= _DEFINED
            out[i][take] = rendered.albedo[take]
        self.seconds += time.perf_counter() - start
        return out


def synchronised_sample(
    model: Denoiser,
    conditions: Conditions,
    objective: Objective,
    generator: torch.Generator,
    targets: torch.Tensor,
    settings: DiffusionSettings,
    fuse: Callable[[np.ndarray], np.ndarray] | None,
) -> torch.Tensor:
    """Denoise the targets of one batch with synchronised diffusion, then re-noise and finish.

    conditions : the whole batch (targets then references), `make_conditions(batch, known)`
    targets    : (B,) bool, the patches to denoise
    fuse       : (n_targets, H, W, 3) albedo in [0, 1] -> the same, fused across targets
                 (`UVFusion`); None (or settings.sync_steps == 0) samples without synchronising
    returns    : (n_targets, 3, H, W) float32 albedo in [0, 1]
    """
    import torch

    from stages.model.batch import to_albedo, to_model_space
    from stages.model.sampler import sample

    steps, sync = settings.steps, settings.sync_steps
    common = {"steps": steps, "eta": settings.eta, "targets": targets,
              "anchor_known": settings.anchor_known}
    if fuse is None or sync == 0:
        return sample(model, conditions, objective, generator, **common).albedo

    def fused(step: int, t: int, x0: torch.Tensor) -> torch.Tensor:
        images = to_albedo(x0).permute(0, 2, 3, 1).cpu().numpy()
        out = torch.from_numpy(fuse(images)).permute(0, 3, 1, 2).to(x0.device, x0.dtype)
        return to_model_space(out)

    # 1. Synchronised steps; the fused prediction after the last of them is the guidance.
    guided = sample(model, conditions, objective, generator, x0_hook=fused, stop_step=sync,
                    **common)
    if sync == steps:
        return guided.albedo
    # 2. Re-noise the rendered guidance texture and finish per camera.
    guidance = guided.z0
    start = steps - settings.renoise_steps
    t_start = objective.sampling_times(steps)[start]
    noise = torch.randn(tuple(guidance.shape), generator=generator).to(guidance.device,
                                                                      guidance.dtype)
    z_t = objective.add_noise(guidance, noise, t_start)
    return sample(model, conditions, objective, generator, z_t=z_t, start_step=start,
                  **common).albedo
