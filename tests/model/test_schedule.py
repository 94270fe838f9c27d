"""The scaled-linear schedule matches appendix C, its zero-terminal-SNR rescaling matches Lin et
al.; every objective's noising, target and prediction convert exactly and its sampling times
are what its module says."""

from __future__ import annotations

import math

import pytest
import torch

from stages.model.objective import OBJECTIVES, make_objective, objective_from_dict
from stages.model.schedule import rescale_zero_terminal_snr, scaled_linear_schedule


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


def test_zero_terminal_snr_rescaling():
    schedule = scaled_linear_schedule()
    rescaled = rescale_zero_terminal_snr(schedule)
    assert float(rescaled.alpha_bars[1000]) == 0.0 and float(rescaled.betas[1000]) == 1.0
    assert float(rescaled.alpha_bars[1]) == pytest.approx(float(schedule.alpha_bars[1]), abs=1e-15)
    assert bool((rescaled.alpha_bars[1:] < rescaled.alpha_bars[:-1]).all())
    torch.testing.assert_close(rescaled.alpha_bars, torch.cumprod(rescaled.alphas, 0))
    # Lin et al.: sqrt(bar(alpha)) is an affine map of the original's
    old, new = schedule.alpha_bars[1:].sqrt(), rescaled.alpha_bars[1:].sqrt()
    slope = (new[0] - new[-1]) / (old[0] - old[-1])
    torch.testing.assert_close(new, (old - old[-1]) * slope, atol=1e-12, rtol=0)


@pytest.mark.parametrize("name", OBJECTIVES)
def test_prediction_recovers_x0_and_eps_from_the_target(name):
    objective = make_objective(name)
    g = torch.Generator().manual_seed(0)
    x0 = torch.randn(5, 3, 4, 4, generator=g, dtype=torch.float64)
    eps = torch.randn(5, 3, 4, 4, generator=g, dtype=torch.float64)
    t = torch.tensor([0.001, 0.002, 0.2, 0.35, 0.999], dtype=torch.float64)
    z_t = objective.add_noise(x0, eps, t)
    p = objective.predict(z_t, objective.loss_target(x0, eps, t), t)
    torch.testing.assert_close(p.x0, x0, atol=1e-10, rtol=0)
    torch.testing.assert_close(p.eps, eps, atol=1e-8, rtol=0)
    q = objective.with_x0(z_t, x0, t)
    torch.testing.assert_close(q.eps, eps, atol=1e-8, rtol=0)
    assert objective_from_dict(objective.to_dict()).to_dict() == objective.to_dict()


def test_the_start_of_sampling_carries_no_information_about_x0():
    x0 = torch.full((2, 3, 4, 4), 0.7)
    noise = torch.randn(2, 3, 4, 4, generator=torch.Generator().manual_seed(0))
    for name in ("diffusion", "flow"):  # pure noise at t = 1 (zero terminal SNR)
        objective = make_objective(name)
        torch.testing.assert_close(objective.add_noise(x0, noise, 1.0), noise)
    posterior = make_objective("posterior_flow")  # the mean stage sees nothing at all
    assert torch.equal(posterior.add_noise(x0, noise, 1.0), torch.zeros_like(x0))
    legacy = make_objective("diffusion", zero_terminal_snr=False)  # SD's schedule leaks x0
    leak = legacy.add_noise(x0, noise, 1.0) - noise * (1 - 0.0047) ** 0.5
    assert float(leak.mean()) == pytest.approx(0.7 * 0.0047**0.5, rel=0.01)


def test_sampling_times():
    diffusion = make_objective("diffusion")
    assert diffusion.sampling_times(4) == [1.0, 0.75, 0.5, 0.25]  # trailing spacing
    times = diffusion.sampling_times(20)
    assert times[0] == 1.0 and times[-1] == 0.05 and len(set(times)) == 20
    with pytest.raises(ValueError, match=r"steps must be in 1\.\.1000, got 0"):
        diffusion.sampling_times(0)
    assert make_objective("flow").sampling_times(4) == [1.0, 0.75, 0.5, 0.25]
    shifted = make_objective("flow", shift=3.0).sampling_times(4)
    assert shifted[0] == 1.0 and shifted[2] == pytest.approx(0.75)  # 3 x 0.5 / (1 + 2 x 0.5)
    posterior = make_objective("posterior_flow", detail_time=0.4)
    assert posterior.sampling_times(1) == [1.0]
    assert posterior.sampling_times(5) == pytest.approx([1.0, 0.4, 0.3, 0.2, 0.1])


def test_training_times_cover_what_sampling_visits():
    g = torch.Generator().manual_seed(0)
    t = make_objective("diffusion").training_times(4000, g)
    assert float(t.min()) == pytest.approx(0.001) and float(t.max()) == 1.0
    t = make_objective("posterior_flow", mean_share=0.5, detail_time=0.4).training_times(4000, g)
    at_mean = t == 1.0
    assert 0.45 < float(at_mean.double().mean()) < 0.55
    assert float(t[~at_mean].max()) <= 0.4 and float(t[~at_mean].min()) >= 1e-3
    t = make_objective("flow").training_times(4000, g)
    assert 0.45 < float(t.median()) < 0.55 and float(t.min()) > 0 and float(t.max()) <= 1


def test_times_outside_0_1_are_rejected():
    objective = make_objective("flow")
    x = torch.zeros(2, 3, 2, 2)
    with pytest.raises(ValueError, match=r"times must lie in \[0, 1\], got 0\.1\.\.1\.5"):
        objective.add_noise(x, x, torch.tensor([0.1, 1.5]))
    with pytest.raises(ValueError, match=r"t must be one float or \(B,\) = \(2,\) times"):
        objective.add_noise(x, x, torch.tensor([0.1, 0.2, 0.3]))
    with pytest.raises(ValueError, match="with_x0 needs t > 0"):
        objective.with_x0(x, x, 0.0)
    with pytest.raises(ValueError, match="objective must be one of"):
        make_objective("score")
