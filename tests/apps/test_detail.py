"""The detail transfer of `complete`'s `detail: geometry_nn` (stages.apps.detail)."""

import numpy as np
import pytest

from stages.apps.detail import detail_gain, high_pass, transfer_detail

T = 64


def _stripes(period: float, amplitude: float) -> np.ndarray:
    x = np.arange(T, dtype=np.float32)
    wave = 0.5 + amplitude * np.sin(2 * np.pi * x / period)
    return np.repeat(np.broadcast_to(wave[None, :, None], (T, T, 1)), 3, axis=2).copy()


@pytest.fixture
def scene():
    """Left half known (stripes of amplitude 0.2), right half unseen, a flat completion there,
    the donor the same stripes at twice the amplitude, the border column unmapped."""
    known = np.zeros((T, T), bool)
    known[:, : T // 2] = True
    mapped = np.ones((T, T), bool)
    mapped[:, -1] = False
    texture = np.where(known[..., None], _stripes(4.0, 0.2), 0.0).astype(np.float32)
    completion = np.where(known[..., None], texture, 0.5).astype(np.float32)
    return texture, completion, _stripes(4.0, 0.4), known, mapped


def test_the_gain_matches_the_known_detail_energy(scene):
    texture, completion, donor, known, mapped = scene
    gain = detail_gain(completion, donor, texture, known, mapped, 2.0)
    # the donor's stripes are twice the known ones: half of them is the known energy
    assert gain == pytest.approx(0.5, abs=0.02)
    out, g = transfer_detail(completion, donor, texture, known, mapped, sigma=2.0)
    assert g == gain
    unseen = mapped & ~known
    hp = high_pass(out, mapped, 2.0)
    inner = np.zeros_like(known)
    inner[:, 8:24] = True
    inner_unseen = np.zeros_like(known)
    inner_unseen[:, 40:56] = True
    energy = lambda m: (hp[m] ** 2).sum(axis=1).mean()  # noqa: E731
    assert energy(inner_unseen) == pytest.approx(energy(inner), rel=0.05)
    # known texels bit-identical, unmapped ones untouched, only unseen texels changed
    assert np.array_equal(out[known], completion[known])
    assert np.array_equal(out[~mapped], completion[~mapped])
    assert not np.allclose(out[unseen], completion[unseen])
    assert out.dtype == completion.dtype and out.min() >= 0.0 and out.max() <= 1.0


def test_no_gain_where_the_completion_is_already_as_detailed(scene):
    texture, _, donor, known, mapped = scene
    detailed = np.where(known[..., None], texture, _stripes(4.0, 0.3))
    assert detail_gain(detailed, donor, texture, known, mapped, 2.0) == 0.0
    out, gain = transfer_detail(detailed, donor, texture, known, mapped)
    assert gain == 0.0 and np.array_equal(out, detailed)


def test_the_gain_is_capped_at_the_donors_detail(scene):
    texture, completion, _, known, mapped = scene
    weak = _stripes(4.0, 0.05)
    assert detail_gain(completion, weak, texture, known, mapped, 2.0) == 1.0


def test_the_high_pass_does_not_read_outside_its_mask():
    texture = np.full((T, T, 3), 0.25, np.float32)
    mask = np.zeros((T, T), bool)
    mask[:, : T // 2] = True
    texture[~mask] = 1.0  # what lies outside the mask must not bleed into the blur
    hp = high_pass(texture, mask, 3.0)
    assert np.abs(hp[mask]).max() < 1e-5


def test_bad_inputs_say_what_is_wrong(scene):
    texture, completion, donor, known, mapped = scene
    with pytest.raises(ValueError, match="one shape"):
        transfer_detail(completion, donor[:32], texture, known, mapped)
    with pytest.raises(ValueError, match="sigma must be positive"):
        transfer_detail(completion, donor, texture, known, mapped, sigma=0.0)
