"""DDIM with an oracle model returns the known x0; references stay clean; hooks and restarts."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from stages.model.batch import Conditions, make_conditions
from stages.model.denoiser import EncodedConditions
from stages.model.sampler import ddim_sample, ddim_timesteps
from stages.model.schedule import NoiseSchedule, scaled_linear_schedule
from stages.model.unet import PatchUNet
from tests.model.synthetic import synthetic_batch, tiny_config


class Oracle(nn.Module):
    """Returns the exact v for a known x0: v = sqrt(a) eps - sqrt(1 - a) x0 with
    eps = (z_t - sqrt(a) x0) / sqrt(1 - a). Records the (z_t, t) it was called with."""

    latent_channels = 3
    latent_scale = 1

    def __init__(self, x0: torch.Tensor, schedule: NoiseSchedule):
        super().__init__()
        self.x0, self.schedule, self.calls = x0, schedule, []

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        return x

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        return z

    def encode_conditions(self, conditions: Conditions) -> EncodedConditions:
        return EncodedConditions(conditions.keep, conditions.reference)

    def forward(self, z_t, t, conditions):
        self.calls.append((z_t.clone(), t.clone()))
        eps = self.schedule.eps_from_x0(z_t, self.x0, t)
        return self.schedule.v_target(self.x0, eps, t)


def _setup(count: int = 3):
    schedule = scaled_linear_schedule()
    batch = synthetic_batch(count, 16)
    x0 = 2 * batch.albedo - 1
    return schedule, batch, x0, Oracle(x0, schedule)


@pytest.mark.parametrize("steps", [20, 4])
@pytest.mark.parametrize("eta", [0.0, 1.0])
def test_oracle_ddim_returns_the_known_x0(steps, eta):
    schedule, batch, x0, oracle = _setup()
    conditions = make_conditions(batch, torch.zeros_like(batch.known))
    result = ddim_sample(
        oracle, conditions, schedule, torch.Generator().manual_seed(0), steps=steps, eta=eta
    )
    assert len(oracle.calls) == steps
    assert [int(t[0]) for _, t in oracle.calls] == ddim_timesteps(1000, steps)
    torch.testing.assert_close(result.z0, x0, atol=2e-5, rtol=0)
    torch.testing.assert_close(result.albedo, batch.albedo, atol=1e-5, rtol=0)


def test_references_stay_clean_and_only_targets_come_back():
    schedule, batch, x0, oracle = _setup(4)
    targets = torch.tensor([True, False, True, False])
    keep = torch.where(targets[:, None, None, None], 0.0, batch.known)
    conditions = make_conditions(batch, keep)
    result = ddim_sample(
        oracle, conditions, schedule, torch.Generator().manual_seed(1), steps=4, targets=targets
    )
    assert result.albedo.shape == (2, 3, 16, 16)
    torch.testing.assert_close(result.z0, x0[targets], atol=2e-5, rtol=0)
    first_z = oracle.calls[0][0]
    for z_in, t_in in oracle.calls:
        assert t_in.tolist() == [t_in[0].item(), 1, t_in[2].item(), 1]
        # references: their masked albedo at t = 1, the same input every step
        assert torch.equal(z_in[~targets], first_z[~targets])
        expected = conditions.masked_albedo[~targets]
        assert float((z_in[~targets] - expected).abs().max()) < 0.15  # sqrt(1 - a_1) = 0.029


def test_hook_sees_every_step_and_its_replacement_is_used():
    schedule, batch, x0, oracle = _setup()
    conditions = make_conditions(batch, batch.known)
    replacement = torch.zeros_like(x0)
    seen = []

    def fuse(step: int, t: int, predicted: torch.Tensor) -> torch.Tensor | None:
        seen.append((step, t))
        torch.testing.assert_close(predicted, x0, atol=2e-5, rtol=0)
        return replacement if step == 3 else None  # replace only at the last of 4 steps

    result = ddim_sample(
        oracle, conditions, schedule, torch.Generator().manual_seed(0), steps=4, x0_hook=fuse
    )
    assert seen == [(0, 1000), (1, 750), (2, 500), (3, 250)]
    torch.testing.assert_close(result.z0, replacement, atol=1e-6, rtol=0)


def test_restart_from_a_given_z_t_and_step():
    schedule, batch, x0, oracle = _setup()
    conditions = make_conditions(batch, batch.known)
    g = torch.Generator().manual_seed(3)
    start = 12
    t_start = ddim_timesteps(1000, 20)[start]
    z_t = schedule.add_noise(x0, torch.randn(x0.shape, generator=g), t_start)
    result = ddim_sample(oracle, conditions, schedule, g, steps=20, z_t=z_t, start_step=start)
    assert len(oracle.calls) == 20 - start
    assert torch.equal(oracle.calls[0][0], z_t)
    torch.testing.assert_close(result.z0, x0, atol=2e-5, rtol=0)
    with pytest.raises(ValueError, match="start_step > 0 needs z_t"):
        ddim_sample(oracle, conditions, schedule, g, steps=20, start_step=5)
    with pytest.raises(ValueError, match=r"targets must be a \(B,\) = \(3,\) bool mask"):
        ddim_sample(oracle, conditions, schedule, g, targets=torch.zeros(3, dtype=torch.bool))


def test_sampling_is_a_function_of_the_generator():
    schedule = scaled_linear_schedule()
    batch = synthetic_batch(2, 16)
    torch.manual_seed(0)
    model = PatchUNet(tiny_config()).eval()
    conditions = make_conditions(batch, batch.known)
    runs = [
        ddim_sample(model, conditions, schedule, torch.Generator().manual_seed(s), steps=3, eta=1)
        for s in (4, 4, 5)
    ]
    assert torch.equal(runs[0].z0, runs[1].z0)
    assert not torch.equal(runs[0].z0, runs[2].z0)
    assert runs[0].albedo.min() >= 0 and runs[0].albedo.max() <= 1


class _Wrong(Oracle):
    """Predicts the exact v of a wrong x0 (the true one shifted by +0.5)."""

    def forward(self, z_t, t, conditions):
        eps = self.schedule.eps_from_x0(z_t, self.x0 + 0.5, t)
        return self.schedule.v_target(self.x0 + 0.5, eps, t)


def test_anchoring_holds_the_kept_pixels_and_only_those():
    schedule, batch, x0, _ = _setup()
    wrong = _Wrong(x0, schedule)
    keep = batch.known.clone()
    keep[..., 8:] = 0
    conditions = make_conditions(batch, keep)
    free = ddim_sample(wrong, conditions, schedule, torch.Generator().manual_seed(0), steps=10)
    held = ddim_sample(wrong, conditions, schedule, torch.Generator().manual_seed(0), steps=10,
                       anchor_known=True)
    kept = keep.bool().expand(-1, 3, -1, -1)
    torch.testing.assert_close(held.z0[kept], x0[kept], atol=1e-5, rtol=0)
    assert float((free.z0[kept] - x0[kept]).abs().min()) > 0.4  # unanchored: the wrong x0
    assert float((held.z0[~kept] - free.z0[~kept]).abs().max()) > 0.0


def test_stop_step_returns_the_prediction_at_that_step():
    schedule, batch, x0, oracle = _setup()
    conditions = make_conditions(batch, torch.zeros_like(batch.known))
    seen = []
    out = ddim_sample(oracle, conditions, schedule, torch.Generator().manual_seed(0), steps=20,
                      stop_step=8, x0_hook=lambda i, t, x: seen.append(i) or x * 0.5)
    assert seen == list(range(8)) and len(oracle.calls) == 8
    torch.testing.assert_close(out.z0, 0.5 * x0, atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="stop_step"):
        ddim_sample(oracle, conditions, schedule, torch.Generator().manual_seed(0), steps=20,
                    stop_step=0)
