"""The two-stage objective for small compute budgets, after Ohayon, Michaeli and Elad 2025,
"Posterior-Mean Rectified Flow: towards minimum MSE photo-realistic image restoration".

Stage 1, the posterior mean: at t = 1 the network sees no noisy sample at all (z_1 = 0) and is
trained by MSE to the clean target, so it learns E[x0 | conditions], the prediction with the
least squared error: the known pixels, the references and the geometry decide it, and it
carries no sampling noise. Stage 2, the detail: the posterior mean is re-noised to a small time
`detail_time` and a rectified flow (x-prediction, `flow.py`) runs from there to t = 0, adding the
texture detail the mean averages away. One network serves both stages (its time input tells
them apart); a `mean_share` of each training batch's patches train stage 1, the rest train the
flow on t in (0, detail_time], the only times it is sampled at.

PMRF proper trains the flow from the predicted mean plus noise; here the flow is the ordinary
rectified flow restricted to small t and started from the re-noised mean, which needs one
network pass per training step instead of two (the SDEdit form of the same idea). Sampling with
`steps` = 1 returns the posterior mean; `steps` = n runs the mean and n - 1 flow steps. The
trade-off is the perception-distortion one (Blau and Michaeli 2018): the mean is best on PSNR,
detail costs PSNR and buys texture statistics.
"""

from __future__ import annotations

from typing import Any

import torch

from stages.model.flow import RectifiedFlow
from stages.model.objective import broadcast_time


class PosteriorFlow(RectifiedFlow):
    """Posterior mean at t = 1, then a short rectified flow from t = detail_time.

    mean_share  : share of training patches at the posterior-mean stage (t = 1)
    detail_time : time the mean is re-noised to before the flow (0 < detail_time < 1)
    """

    name = "posterior_flow"
    # the mean alone, fused across cameras (more steps: the flow from step 1); on the quick
    # benchmark the 4 detail steps cost 1.3 dB of PSNR and 0.11 SSIM for 0.18 less SWD
    sampling_defaults = (1, 1, 1)

    def __init__(self, mean_share: float = 0.5, detail_time: float = 0.4):
        super().__init__()
        if not 0.0 < mean_share <= 1.0:
            raise ValueError(f"mean_share must be in (0, 1], got {mean_share}")
        if not self.clean_time < detail_time < 1.0:
            raise ValueError(f"detail_time must be in ({self.clean_time}, 1), got {detail_time}")
        self.mean_share, self.detail_time = float(mean_share), float(detail_time)

    def training_times(self, count: int, generator: torch.Generator) -> torch.Tensor:
        mean = torch.rand(count, generator=generator, dtype=torch.float64) < self.mean_share
        flow = torch.rand(count, generator=generator, dtype=torch.float64) * self.detail_time
        return torch.where(mean, 1.0, flow.clamp(min=self.clean_time))

    def add_noise(self, x0, eps, t):
        """(1 - t) x0 + t eps on the flow, and 0 (no sample at all) at the mean stage t = 1."""
        at_mean = (broadcast_time(t, x0) == 1.0).to(x0.device)
        return torch.where(at_mean, torch.zeros_like(x0), super().add_noise(x0, eps, t))

    def sampling_times(self, steps: int) -> list[float]:
        """[1] then steps - 1 evenly spaced flow times from detail_time down."""
        if steps < 1:
            raise ValueError(f"steps must be >= 1, got {steps}")
        flow = [self.detail_time * (1.0 - i / (steps - 1)) for i in range(steps - 1)]
        return [1.0, *flow]

    def step(self, prediction, t, t_next, noise, eta):
        """From the mean stage the flow starts at the re-noised mean (always fresh noise);
        later steps are rectified-flow Euler steps."""
        if t == 1.0:
            return (1.0 - t_next) * prediction.x0 + t_next * noise
        return super().step(prediction, t, t_next, noise, eta)

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "mean_share": self.mean_share,
                "detail_time": self.detail_time}
