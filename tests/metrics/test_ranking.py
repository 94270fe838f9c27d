"""The best method per metric and the report's verdict line."""

from __future__ import annotations

import math

import pytest

from stages.metrics.ranking import BETTER, best_methods, verdict

METHODS = {
    "gloss": {"swd": 0.30, "psnr_unseen": 16.2, "ssim_unseen": 0.50, "known_error": 0.0},
    "telea": {"swd": 0.25, "psnr_unseen": 14.8, "ssim_unseen": 0.55, "known_error": 0.0},
    "mean_colour": {"swd": 0.98, "psnr_unseen": 16.2, "ssim_unseen": math.nan,
                    "known_error": 0.0},
}


def test_best_follows_each_metrics_direction_and_shares_ties():
    best = best_methods(METHODS, BETTER)
    assert best == {"swd": ["telea"], "psnr_unseen": ["gloss", "mean_colour"],
                    "ssim_unseen": ["telea"]}  # NaN takes no part; all tie on known_error


def test_an_infinite_psnr_written_as_json_text_is_the_best():
    methods = {"gloss": {"psnr_unseen": "inf"}, "telea": {"psnr_unseen": 30.0},
               "nearest": {"psnr_unseen": "n/a"}}
    assert best_methods(methods, BETTER) == {"psnr_unseen": ["gloss"]}


def test_float_noise_is_a_tie():
    # known_error as the smoke run measures it: every method keeps the known texels
    methods = {"gloss": {"known_error": 1.9365e-08}, "geometry_nn": {"known_error": 1.9318e-08},
               "fsr": {"known_error": 2.0393e-08}}
    assert best_methods(methods, BETTER) == {}


def test_a_metric_one_method_has_names_no_winner():
    assert best_methods({"gloss": {"swd": 0.3}, "telea": {}}, {"swd": -1}) == {}


def test_verdict_counts_the_subjects_wins_and_names_the_leader():
    assert verdict(METHODS, BETTER) == ("gloss is best on 1 of 3 metrics (psnr_unseen). "
                                        "Best most often: telea (2 of 3).")
    ahead = {**METHODS, "telea": {**METHODS["telea"], "swd": 0.5, "ssim_unseen": 0.4}}
    assert verdict(ahead, BETTER) == ("gloss is best on 3 of 3 metrics (swd, ssim_unseen, "
                                      "psnr_unseen).")
    assert verdict({"gloss": {"known_error": 0.0}, "telea": {"known_error": 0.0}},
                   BETTER) == "No metric tells the methods apart."


def test_a_direction_other_than_plus_or_minus_one_is_refused():
    with pytest.raises(ValueError, match="use 1 \\(higher is better\\) or -1"):
        best_methods(METHODS, {"swd": 0})
