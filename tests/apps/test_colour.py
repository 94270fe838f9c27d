"""Colour correction: polynomial fits undo known distortions, Reinhard transfer matches Lab
statistics, degenerate inputs fail clearly, outputs keep the contract (float32, [0, 1], shape)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from stages.apps.colour import (
    COLOUR_CORRECTIONS,
    correct_colours,
    fit_polynomial,
    lab_to_linear_rgb,
    linear_rgb_to_lab,
    reinhard_transfer,
)
from stages.io.images import linear_to_srgb

MIXING = np.array([[0.8, 0.1, 0.0], [0.05, 0.9, 0.05], [0.0, 0.1, 0.7]])  # channel gains + cross
OFFSET = np.array([0.05, -0.02, 0.1])


def _image(seed: int, shape=(64, 64), low=0.05, high=0.95) -> np.ndarray:
    return np.random.default_rng(seed).uniform(low, high, (*shape, 3))


def _cie_lab(linear: np.ndarray) -> np.ndarray:
    """CIE L*a*b* (D65) of linear sRGB-primaries RGB, written out from the standard."""
    srgb_to_xyz = np.array(
        [[0.412453, 0.357580, 0.180423], [0.212671, 0.715160, 0.072169],
         [0.019334, 0.119193, 0.950227]]
    )  # fmt: skip
    xyz = linear @ srgb_to_xyz.T / np.array([0.950456, 1.0, 1.088754])
    f = np.where(xyz > 0.008856, np.cbrt(xyz), 7.787 * xyz + 16 / 116)
    lightness = np.where(xyz[..., 1] > 0.008856, 116 * f[..., 1] - 16, 903.3 * xyz[..., 1])
    return np.stack([lightness, 500 * (f[..., 0] - f[..., 1]), 200 * (f[..., 1] - f[..., 2])], -1)


def _lab_stats(colours: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    lab = linear_rgb_to_lab(colours.reshape(-1, 3)).astype(np.float64)
    return lab.mean(axis=0), lab.std(axis=0)


# -- Lab -----------------------------------------------------------------------------------


def test_lab_is_cie_lab_of_the_srgb_colour_and_round_trips():
    linear = _image(0, (2000,), 0.0, 1.0)
    lab = linear_rgb_to_lab(linear)
    assert lab.dtype == np.float32 and lab.shape == linear.shape
    assert np.abs(lab - _cie_lab(linear)).max() < 1e-3  # Lab units, L in [0, 100]
    assert np.abs(lab_to_linear_rgb(lab) - linear).max() < 1e-5
    # The Lab of OpenCV's sRGB path (within its lookup table's error, see the module docstring)
    srgb = linear_to_srgb(linear).astype(np.float32).reshape(-1, 1, 3)
    assert np.abs(lab - cv2.cvtColor(srgb, cv2.COLOR_RGB2Lab).reshape(-1, 3)).max() < 1.0


# -- Polynomial fit --------------------------------------------------------------------------


def test_affine_fit_undoes_a_channel_gain_and_mixing_distortion():
    true = _image(1)
    pred = true @ MIXING.T + OFFSET
    colour_map = fit_polynomial(pred.reshape(-1, 3), true.reshape(-1, 3), degree=1)
    assert colour_map.degree == colour_map.requested_degree == 1
    assert colour_map.exponents.shape == (4, 3)
    assert np.abs(colour_map.apply(pred) - true).max() < 1e-3  # measured 6.5e-5


def test_quadratic_fit_recovers_a_gamma_curve_much_better_than_affine():
    true = _image(2)
    pred = true ** np.array([1 / 2.2, 1.8, 1 / 1.5])  # a different gamma per channel
    rmse = {}
    for degree in (1, 2):
        colour_map = fit_polynomial(pred.reshape(-1, 3), true.reshape(-1, 3), degree)
        assert colour_map.degree == degree
        assert len(colour_map.exponents) == {1: 4, 2: 10}[degree]
        rmse[degree] = float(np.sqrt(((colour_map.apply(pred) - true) ** 2).mean()))
    assert rmse[2] < 0.015 and rmse[2] < 0.4 * rmse[1]  # measured 0.0118 against 0.0389


def test_fewer_samples_fall_back_to_a_lower_degree():
    true = _image(3, (200,))
    pred = true @ MIXING.T + OFFSET
    for n, used in ((200, 3), (199, 2), (100, 2), (99, 1), (40, 1), (39, 0), (1, 0)):
        colour_map = fit_polynomial(pred[:n], true[:n], degree=3)
        assert colour_map.degree == used, n
        assert (colour_map.requested_degree, colour_map.n_samples) == (3, n)
    # degree 0 is a colour offset: the one sample lands (nearly) on its target, all move alike
    offset_only = fit_polynomial(pred[:1], true[:1], degree=2)
    assert offset_only.exponents.tolist() == [[0, 0, 0]]
    assert np.abs(offset_only.apply(pred[:1]) - true[:1]).max() < 1e-4
    expected = np.clip(pred + offset_only.coefficients[0], 0, 1)
    assert np.abs(offset_only.apply(pred) - expected).max() < 1e-6


def test_ridge_keeps_a_rank_deficient_fit_near_the_identity():
    # Grey samples only: r = g = b, so the monomials are collinear and plain least squares is
    # singular; the ridge picks the fit nearest the identity.
    t = np.random.default_rng(4).uniform(0.0, 1.0, (200, 1))
    true = np.repeat(t, 3, axis=1)
    pred = 0.9 * true + 0.05
    colour_map = fit_polynomial(pred, true, degree=2)
    assert colour_map.degree == 2 and np.isfinite(colour_map.coefficients).all()
    assert np.abs(colour_map.apply(pred) - true).max() < 1e-4
    colours = _image(5, (1000,), 0.1, 0.9)
    assert np.abs(colour_map.apply(colours) - colours).max() < 0.1  # measured 0.054


def test_polynomial_inputs_are_checked():
    pred = _image(6, (50,))
    with pytest.raises(ValueError, match=r"paired \(N, 3\).*\(50, 3\) and \(49, 3\)"):
        fit_polynomial(pred, pred[:49])
    with pytest.raises(ValueError, match=r"paired \(N, 3\)"):
        fit_polynomial(pred.reshape(5, 10, 3), pred.reshape(5, 10, 3))
    with pytest.raises(ValueError, match="no samples"):
        fit_polynomial(pred[:0], pred[:0])
    bad = pred.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="target holds 1 NaN"):
        fit_polynomial(pred, bad)
    with pytest.raises(ValueError, match=r"degree in 0\.\.3"):
        fit_polynomial(pred, pred, degree=4)
    with pytest.raises(ValueError, match="ridge > 0"):
        fit_polynomial(pred, pred, ridge=0.0)
    with pytest.raises(ValueError, match="colours holds 1 NaN"):
        fit_polynomial(pred, pred, degree=1).apply(bad)


# -- Reinhard transfer ---------------------------------------------------------------------


def test_reinhard_matches_the_reference_lab_mean_and_std():
    colours = _image(7, (32, 32), 0.1, 0.5)
    source_mask = np.zeros((32, 32), dtype=bool)
    source_mask[:16] = True
    reference = _image(8, (40, 40), 0.2, 0.4) * np.array([1.0, 0.8, 0.6])  # warmer, flatter
    reference_mask = np.random.default_rng(9).random((40, 40)) < 0.5
    corrected = reinhard_transfer(colours, source_mask, reference, reference_mask)
    assert corrected.dtype == np.float32 and corrected.shape == colours.shape
    assert ((corrected > 0) & (corrected < 1)).all()  # in gamut: nothing was clipped
    mean, std = _lab_stats(corrected[source_mask])
    reference_mean, reference_std = _lab_stats(reference[reference_mask])
    assert np.abs(mean - reference_mean).max() < 1e-3  # Lab units; measured ~2e-5
    assert np.abs(std - reference_std).max() < 1e-3
    assert np.abs(reference_mean - _lab_stats(colours[source_mask])[0]).max() > 5  # it moved


def test_reinhard_is_the_identity_when_source_and_reference_are_one_set():
    colours = _image(10, (48, 48), 0.0, 1.0)
    mask = np.random.default_rng(11).random((48, 48)) < 0.3
    assert np.abs(reinhard_transfer(colours, mask, colours, mask) - colours).max() < 1e-5
    assert np.abs(reinhard_transfer(colours, None, colours, None) - colours).max() < 1e-5


def test_reinhard_moves_a_constant_source_onto_the_reference_mean_colour():
    colours = np.tile([0.3, 0.2, 0.1], (10, 1))  # std 0 in every channel: scale stays 1
    reference = _image(12, (500,), 0.3, 0.5)
    corrected = reinhard_transfer(colours, None, reference, None)
    assert np.isfinite(corrected).all() and np.ptp(corrected, axis=0).max() == 0
    reference_mean, _ = _lab_stats(reference)
    assert np.abs(linear_rgb_to_lab(corrected[:1])[0] - reference_mean).max() < 1e-3


def test_reinhard_clips_out_of_gamut_results_and_out_of_range_input():
    colours = _image(13, (20, 20), 0.0, 1.0)
    colours[0, 0] = [1.4, -0.2, 0.5]  # a model overshoot: clipped before conversion
    reference = _image(14, (100,), 0.0, 1.0) ** 3  # darker and more spread: some results clip
    corrected = reinhard_transfer(colours, None, reference, None)
    assert corrected.dtype == np.float32 and corrected.shape == (20, 20, 3)
    assert corrected.min() >= 0 and corrected.max() <= 1 and (corrected == 0).any()


def test_reinhard_inputs_are_checked():
    colours = _image(15, (8, 8))
    mask = np.ones((8, 8), dtype=bool)
    with pytest.raises(ValueError, match="source_mask selects no colours of colours"):
        reinhard_transfer(colours, ~mask, colours, mask)
    with pytest.raises(ValueError, match="reference_mask selects no colours of reference"):
        reinhard_transfer(colours, mask, colours, ~mask)
    with pytest.raises(ValueError, match=r"source_mask must be a bool array.*\(8, 8\).*int64"):
        reinhard_transfer(colours, mask.astype(np.int64), colours, mask)
    with pytest.raises(ValueError, match=r"reference_mask must be a bool array.*\(8, 8\)"):
        reinhard_transfer(colours, mask, colours, mask[:4])
    with pytest.raises(ValueError, match=r"colours must be \(\.\.\., 3\) float RGB.*\(8, 8, 4\)"):
        reinhard_transfer(np.ones((8, 8, 4)), mask, colours, mask)
    with pytest.raises(ValueError, match=r"reference must be \(\.\.\., 3\) float RGB.*uint8"):
        reinhard_transfer(colours, mask, np.zeros((8, 8, 3), np.uint8), mask)
    bad = colours.copy()
    bad[2, 3, 0] = np.nan
    with pytest.raises(ValueError, match="colours holds 1 NaN"):
        reinhard_transfer(bad, mask, colours, mask)
    # NaN in the reference outside its mask is never read
    outside = mask.copy()
    outside[2, 3] = False
    assert np.isfinite(reinhard_transfer(colours, mask, bad, outside)).all()
    with pytest.raises(ValueError, match=r"reference\[reference_mask\] holds 1 NaN"):
        reinhard_transfer(colours, mask, bad, mask)


# -- One entry point ------------------------------------------------------------------------


@pytest.mark.parametrize("method", COLOUR_CORRECTIONS)
@pytest.mark.parametrize("shape", [(16, 16), (300,)])
def test_every_correction_keeps_the_output_contract(method, shape):
    true = _image(16, shape)
    colours = (true @ MIXING.T + OFFSET).astype(np.float32)
    colours[(0,) * len(shape)] = [1.2, -0.1, 0.5]
    corrected = correct_colours(
        method,
        colours,
        pred_pairs=colours.reshape(-1, 3),
        target_pairs=true.reshape(-1, 3),
        reference=true,
    )
    assert corrected.dtype == np.float32 and corrected.shape == colours.shape
    assert corrected.min() >= 0 and corrected.max() <= 1
    if method == "none":
        np.testing.assert_array_equal(corrected, np.clip(colours, 0, 1))


def test_correct_colours_dispatches_and_says_what_is_missing():
    true = _image(17, (500,))
    pred = true @ MIXING.T + OFFSET
    by_name = correct_colours("polynomial", pred, pred_pairs=pred, target_pairs=true, degree=1)
    np.testing.assert_array_equal(by_name, fit_polynomial(pred, true, 1).apply(pred))
    mask = np.arange(500) < 200
    by_name = correct_colours("reinhard", pred, source_mask=mask, reference=true)
    np.testing.assert_array_equal(by_name, reinhard_transfer(pred, mask, true, None))
    with pytest.raises(ValueError, match="'reinhard' needs reference="):
        correct_colours("reinhard", pred)
    with pytest.raises(ValueError, match="'polynomial' needs pred_pairs= and target_pairs="):
        correct_colours("polynomial", pred, pred_pairs=pred)
    with pytest.raises(ValueError, match=r"unknown colour correction 'histogram'.*'reinhard'"):
        correct_colours("histogram", pred)


def test_completion_and_fill_settings_refuse_an_unknown_correction():
    from stages.apps.complete import CompletionSettings
    from stages.apps.fill import FillSettings

    for settings in (CompletionSettings, FillSettings):
        assert settings(colour_correction="reinhard").colour_correction == "reinhard"
        with pytest.raises(ValueError, match=r"unknown colour correction 'histogram': use one"):
            settings(colour_correction="histogram")
