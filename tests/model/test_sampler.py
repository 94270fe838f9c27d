"""Sampling with an oracle model returns the known x0 for every objective; references stay
clean; hooks, anchoring and restarts."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from stages.model.batch import Conditions, make_conditions
from stages.model.denoiser import EncodedConditions
from stages.model.objective import NETWORK_TIME_SCALE, OBJECTIVES, Objective, make_objective
from stages.model.sampler import sample
from stages.model.unet import PatchUNet
from tests.model.synthetic import synthetic_batch, tiny_config


class Oracle(nn.Module):
    """Outputs the objective's exact target for a known x0 at whatever z_t it is given, so the
    sampler's x0 estimate is x0 at every step. Records the (z_t, network time) of each call."""

    latent_channels = 3
    latent_scale = 1

    def __init__(self, x0: torch.Tensor, objective: Objective, shift: float = 0.0):
        super().__init__()
        self.x0, self.objective, self.shift, self.calls = x0, objective, shift, []

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        return x

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        return z

    def encode_conditions(self, conditions: Conditions) -> EncodedConditions:
        return EncodedConditions(conditions.keep, conditions.reference)

    def forward(self, z_t, time, conditions):
        self.calls.append((z_t.clone(), time.clone()))
        t = time.double() / NETWORK_TIME_SCALE
        x0 = self.x0 + self.shift
        return self.objective.loss_target(x0, self.objective.with_x0(z_t, x0, t).eps, t)


def _setup(name: str = "diffusion", count: int = 3):
    objective = make_objective(name)
    batch = synthetic_batch(count, 16)
    x0 = 2 * batch.albedo - 1
    return objective, batch, x0, Oracle(x0, objective)


@pytest.mark.parametrize("name", OBJECTIVES)
@pytest.mark.parametrize("steps", [20, 4])
@pytest.mark.parametrize("eta", [0.0, 1.0])
def test_oracle_sampling_returns_the_known_x0(name, steps, eta):
    objective, batch, x0, oracle = _setup(name)
    conditions = make_conditions(batch, torch.zeros_like(batch.known))
    result = sample(
        oracle, conditions, objective, torch.Generator().manual_seed(0), steps=steps, eta=eta
    )
    assert len(oracle.calls) == steps
    times = [float(t[0]) / NETWORK_TIME_SCALE for _, t in oracle.calls]
    assert times == pytest.approx(objective.sampling_times(steps))
    torch.testing.assert_close(result.z0, x0, atol=2e-5, rtol=0)
    torch.testing.assert_close(result.albedo, batch.albedo, atol=1e-5, rtol=0)


@pytest.mark.parametrize("name", OBJECTIVES)
def test_references_stay_clean_and_only_targets_come_back(name):
    objective, batch, x0, oracle = _setup(name, 4)
    targets = torch.tensor([True, False, True, False])
    keep = torch.where(targets[:, None, None, None], 0.0, batch.known)
    conditions = make_conditions(batch, keep)
    result = sample(
        oracle, conditions, objective, torch.Generator().manual_seed(1), steps=4, targets=targets
    )
    assert result.albedo.shape == (2, 3, 16, 16)
    torch.testing.assert_close(result.z0, x0[targets], atol=2e-5, rtol=0)
    first_z = oracle.calls[0][0]
    clean = objective.clean_time * NETWORK_TIME_SCALE
    for z_in, t_in in oracle.calls:
        assert t_in[~targets].tolist() == pytest.approx([clean, clean])
        # references: their masked albedo at the clean time, the same input every step
        assert torch.equal(z_in[~targets], first_z[~targets])
        expected = conditions.masked_albedo[~targets]
        assert float((z_in[~targets] - expected).abs().max()) < 0.15


def test_hook_sees_every_step_and_its_replacement_is_used():
    objective, batch, x0, oracle = _setup()
    conditions = make_conditions(batch, batch.known)
    replacement = torch.zeros_like(x0)
    seen = []

    def fuse(step: int, t: float, predicted: torch.Tensor) -> torch.Tensor | None:
        seen.append((step, t))
        torch.testing.assert_close(predicted, x0, atol=2e-5, rtol=0)
        return replacement if step == 3 else None  # replace only at the last of 4 steps

    result = sample(
        oracle, conditions, objective, torch.Generator().manual_seed(0), steps=4, x0_hook=fuse
    )
    assert seen == [(0, 1.0), (1, 0.75), (2, 0.5), (3, 0.25)]
    torch.testing.assert_close(result.z0, replacement, atol=1e-6, rtol=0)


@pytest.mark.parametrize("name", OBJECTIVES)
def test_restart_from_a_given_z_t_and_step(name):
    objective, batch, x0, oracle = _setup(name)
    conditions = make_conditions(batch, batch.known)
    g = torch.Generator().manual_seed(3)
    start = 3
    t_start = objective.sampling_times(8)[start]
    z_t = objective.add_noise(x0, torch.randn(x0.shape, generator=g), t_start)
    result = sample(oracle, conditions, objective, g, steps=8, z_t=z_t, start_step=start)
    assert len(oracle.calls) == 8 - start
    assert torch.equal(oracle.calls[0][0], z_t)
    torch.testing.assert_close(result.z0, x0, atol=2e-5, rtol=0)
    with pytest.raises(ValueError, match="start_step > 0 needs z_t"):
        sample(oracle, conditions, objective, g, steps=8, start_step=5)
    with pytest.raises(ValueError, match=r"targets must be a \(B,\) = \(3,\) bool mask"):
        sample(oracle, conditions, objective, g, targets=torch.zeros(3, dtype=torch.bool))


@pytest.mark.parametrize("name", OBJECTIVES)
def test_sampling_is_a_function_of_the_generator(name):
    objective = make_objective(name)
    batch = synthetic_batch(2, 16)
    torch.manual_seed(0)
    model = PatchUNet(tiny_config()).eval()
    conditions = make_conditions(batch, batch.known)
    runs = [
        sample(model, conditions, objective, torch.Generator().manual_seed(s), steps=3, eta=1)
        for s in (4, 4, 5)
    ]
    assert torch.equal(runs[0].z0, runs[1].z0)
    assert not torch.equal(runs[0].z0, runs[2].z0)
    assert runs[0].albedo.min() >= 0 and runs[0].albedo.max() <= 1


def test_the_posterior_mean_alone_is_deterministic():
    objective = make_objective("posterior_flow")
    batch = synthetic_batch(2, 16)
    torch.manual_seed(0)
    model = PatchUNet(tiny_config()).eval()
    conditions = make_conditions(batch, batch.known)
    runs = [sample(model, conditions, objective, torch.Generator().manual_seed(s), steps=1).z0
            for s in (1, 2)]
    assert torch.equal(runs[0], runs[1])


@pytest.mark.parametrize("name", OBJECTIVES)
def test_anchoring_holds_the_kept_pixels_and_only_those(name):
    objective, batch, x0, _ = _setup(name)
    wrong = Oracle(x0, objective, shift=0.5)  # the exact target of a wrong x0
    keep = batch.known.clone()
    keep[..., 8:] = 0
    conditions = make_conditions(batch, keep)
    free = sample(wrong, conditions, objective, torch.Generator().manual_seed(0), steps=10)
    held = sample(wrong, conditions, objective, torch.Generator().manual_seed(0), steps=10,
                  anchor_known=True)
    kept = keep.bool().expand(-1, 3, -1, -1)
    torch.testing.assert_close(held.z0[kept], x0[kept], atol=1e-5, rtol=0)
    assert float((free.z0[kept] - x0[kept]).abs().min()) > 0.4  # unanchored: the wrong x0
    # the oracle is pixelwise, so anchoring leaves the other pixels where they were
    torch.testing.assert_close(held.z0[~kept], free.z0[~kept], atol=1e-5, rtol=0)


def test_stop_step_returns_the_prediction_at_that_step():
    objective, batch, x0, oracle = _setup()
    conditions = make_conditions(batch, torch.zeros_like(batch.known))
    seen = []
    out = sample(oracle, conditions, objective, torch.Generator().manual_seed(0), steps=20,
                 stop_step=8, x0_hook=lambda i, t, x: seen.append(i) or x * 0.5)
    assert seen == list(range(8)) and len(oracle.calls) == 8
    torch.testing.assert_close(out.z0, 0.5 * x0, atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="stop_step"):
        sample(oracle, conditions, objective, torch.Generator().manual_seed(0), steps=20,
               stop_step=0)
