"""The band-by-band detail transfer of `complete`'s `detail` (stages.apps.detail)."""

import cv2
import numpy as np
import pytest

from stages.apps.detail import band_gain, bands, transfer_detail

T = 96
SCALES = (1.0, 2.0, 4.0)


def _stripes(amplitude: float) -> np.ndarray:
    """Vertical stripes of two periods (4 and 12 texels), each of the given amplitude."""
    x = np.arange(T, dtype=np.float32)
    wave = 0.5 + amplitude * (np.sin(2 * np.pi * x / 4) + np.sin(2 * np.pi * x / 12))
    return np.repeat(np.broadcast_to(wave[None, :, None], (T, T, 1)), 3, axis=2).copy()


@pytest.fixture
def scene():
    """Left half known (stripes of amplitude 0.1), right half unseen with a flat completion,
    the donor the same stripes at twice the amplitude, the border column unmapped."""
    known = np.zeros((T, T), bool)
    known[:, : T // 2] = True
    mapped = np.ones((T, T), bool)
    mapped[:, -1] = False
    texture = np.where(known[..., None], _stripes(0.1), 0.0).astype(np.float32)
    completion = np.where(known[..., None], texture, 0.5).astype(np.float32)
    return texture, completion, _stripes(0.2), known, mapped


def _energy(texture, mask, region):
    return [float((b[region] ** 2).sum(axis=1).mean()) for b in bands(texture, mask, SCALES)]


def test_each_band_moves_toward_the_known_energy_by_the_strength(scene):
    texture, completion, donor, known, mapped = scene
    unseen = mapped & ~known
    energy = {}
    for strength in (1.0, 0.5):
        out, gains = transfer_detail(completion, donor, texture, known, mapped, scales=SCALES,
                                     strength=strength)
        # the donor's stripes are twice the known ones, the completion has none: in every
        # band a gain of sqrt(strength) / 2 gives strength times the known energy
        assert len(gains) == len(SCALES)
        np.testing.assert_allclose(gains, np.sqrt(strength) / 2, atol=0.03)
        energy[strength] = np.array(_energy(out, mapped, unseen))
        # known texels bit-identical, unmapped ones untouched, only unseen texels changed
        assert np.array_equal(out[known], completion[known])
        assert np.array_equal(out[~mapped], completion[~mapped])
        assert not np.allclose(out[unseen], completion[unseen])
        assert out.dtype == completion.dtype and out.min() >= 0.0 and out.max() <= 1.0
    # half the strength, half the energy put back in every band (the completion had ~none)
    np.testing.assert_allclose(energy[0.5], 0.5 * energy[1.0], rtol=0.05)
    inner_known = np.zeros_like(known)
    inner_known[:, 16:32] = True
    np.testing.assert_allclose(energy[1.0], _energy(texture, known, inner_known), rtol=0.3)


def test_no_strength_or_no_missing_energy_changes_nothing(scene):
    texture, completion, donor, known, mapped = scene
    out, gains = transfer_detail(completion, donor, texture, known, mapped, strength=0.0)
    assert gains == [0.0] * 4 and np.array_equal(out, completion)
    detailed = np.where(known[..., None], texture, _stripes(0.15))
    out, gains = transfer_detail(detailed, donor, texture, known, mapped, scales=(1.0,),
                                 strength=1.0)
    assert gains == [0.0] and np.array_equal(out, detailed)


def test_the_gain_is_capped_at_the_donors_detail():
    rng = np.random.default_rng(0)
    weak = 0.1 * rng.normal(size=(500, 3))
    assert band_gain(np.zeros((500, 3)), weak, target=1.0, strength=1.0) == 1.0
    assert band_gain(np.zeros((500, 3)), np.zeros((500, 3)), target=1.0, strength=1.0) == 0.0
    # no energy yet, half of a target of half the donor's: a quarter of it, gain 1/2
    donor = rng.normal(size=(500, 3))
    gain = band_gain(np.zeros((500, 3)), donor, target=0.5 * (donor ** 2).sum(1).mean(),
                     strength=0.5)
    assert gain == pytest.approx(0.5)


def test_the_bands_do_not_read_outside_their_mask_and_sum_to_the_high_pass():
    texture = np.full((T, T, 3), 0.25, np.float32)
    mask = np.zeros((T, T), bool)
    mask[:, : T // 2] = True
    texture[~mask] = 1.0  # what lies outside the mask must not bleed into the blurs
    assert max(np.abs(b[mask]).max() for b in bands(texture, mask, SCALES)) < 1e-5
    stripes = _stripes(0.1)
    full = np.ones((T, T), bool)
    low = cv2.GaussianBlur(stripes, (0, 0), SCALES[-1])
    np.testing.assert_allclose(sum(bands(stripes, full, SCALES)), stripes - low, atol=1e-5)


def test_bad_inputs_say_what_is_wrong(scene):
    texture, completion, donor, known, mapped = scene
    with pytest.raises(ValueError, match="one shape"):
        transfer_detail(completion, donor[:32], texture, known, mapped)
    with pytest.raises(ValueError, match="increasing positive"):
        transfer_detail(completion, donor, texture, known, mapped, scales=(2.0, 1.0))
    with pytest.raises(ValueError, match="increasing positive"):
        transfer_detail(completion, donor, texture, known, mapped, scales=(0.0, 1.0))
    with pytest.raises(ValueError, match=r"strength must be in \[0, 1\]"):
        transfer_detail(completion, donor, texture, known, mapped, strength=1.5)
