"""The scaled-linear schedule matches appendix C; v, x0 and eps convert exactly."""

from __future__ import annotations

import math

import pytest
import torch

from stages.model.sampler import ddim_timesteps
from stages.model.schedule import scaled_linear_schedule


def test_schedule_values_at_t1_and_tT_match_the_formulas():
    schedule = scaled_linear_schedule()
    assert schedule.num_timesteps == 1000
    assert len(schedule.betas) == len(schedule.alpha_bars) == 1001
    # index 0 is the clean data
    assert float(schedule.betas[0]) == 0.0
    assert float(schedule.alpha_bars[0]) == 1.0
    # t = 1: beta_1 = beta_min, alpha_bar_1 = 1 - beta_min
    assert float(schedule.betas[1]) == pytest.approx(8.5e-4, abs=1e-15)
    assert float(schedule.alpha_bars[1]) == pytest.approx(1 - 8.5e-4, abs=1e-15)
    # t = T: beta_T = beta_max; alpha_bar_T = prod_t (1 - beta_t), computed independently
    assert float(schedule.betas[1000]) == pytest.approx(1.2e-2, abs=1e-15)
    root_min, root_max = math.sqrt(8.5e-4), math.sqrt(1.2e-2)
    product = 1.0
    for t in range(1, 1001):
        product *= 1 - (root_min + (t - 1) / 999 * (root_max - root_min)) ** 2
    assert float(schedule.alpha_bars[1000]) == pytest.approx(product, rel=1e-12)
    assert float(schedule.alpha_bars[1000]) == pytest.approx(0.0047, abs=1e-4)  # SD's value
    # a mid value: beta_t is linear in sqrt(beta)
    mid = (root_min + 499 / 999 * (root_max - root_min)) ** 2
    assert float(schedule.betas[500]) == pytest.approx(mid, rel=1e-14)
    assert bool((schedule.alpha_bars[1:] < schedule.alpha_bars[:-1]).all())
    torch.testing.assert_close(schedule.alpha_bars, torch.cumprod(schedule.alphas, 0))


def test_x0_and_eps_recovered_from_v_and_z_t():
    schedule = scaled_linear_schedule()
    g = torch.Generator().manual_seed(0)
    x0 = torch.randn(5, 3, 4, 4, generator=g, dtype=torch.float64)
    eps = torch.randn(5, 3, 4, 4, generator=g, dtype=torch.float64)
    t = torch.tensor([1, 2, 500, 999, 1000])
    z_t = schedule.add_noise(x0, eps, t)
    v = schedule.v_target(x0, eps, t)
    torch.testing.assert_close(schedule.x0_from_v(z_t, v, t), x0, atol=1e-13, rtol=0)
    torch.testing.assert_close(schedule.eps_from_v(z_t, v, t), eps, atol=1e-13, rtol=0)
    torch.testing.assert_close(schedule.eps_from_x0(z_t, x0, t), eps, atol=1e-10, rtol=0)
    # the coefficients: z_t at t = T is almost pure noise
    a = math.sqrt(float(schedule.alpha_bars[1000]))
    torch.testing.assert_close(z_t[4], a * x0[4] + math.sqrt(1 - a * a) * eps[4])


def test_scalar_t_and_float32_follow_the_input():
    schedule = scaled_linear_schedule()
    x0 = torch.ones(2, 3, 2, 2)
    z = schedule.add_noise(x0, torch.zeros_like(x0), 1)
    assert z.dtype == torch.float32
    torch.testing.assert_close(z, torch.full_like(x0, math.sqrt(1 - 8.5e-4)))


def test_timesteps_outside_the_schedule_are_rejected():
    schedule = scaled_linear_schedule()
    x = torch.zeros(2, 3, 2, 2)
    with pytest.raises(ValueError, match=r"timesteps must lie in 0\.\.1000 .* got 1\.\.1001"):
        schedule.add_noise(x, x, torch.tensor([1, 1001]))
    with pytest.raises(ValueError, match=r"t must be one int or \(B,\) = \(2,\) timesteps"):
        schedule.add_noise(x, x, torch.tensor([1, 2, 3]))
    with pytest.raises(ValueError, match="eps_from_x0 needs t >= 1"):
        schedule.eps_from_x0(x, x, 0)


def test_ddim_timesteps_use_trailing_spacing():
    assert ddim_timesteps(1000, 4) == [1000, 750, 500, 250]
    steps = ddim_timesteps(1000, 20)
    assert steps[0] == 1000 and steps[-1] == 50 and len(set(steps)) == 20
    with pytest.raises(ValueError, match=r"steps must be in 1\.\.1000, got 0"):
        ddim_timesteps(1000, 0)
