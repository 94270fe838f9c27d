"""A view brush relaxes its thresholds, then its camera distance, before it gives up; the brush
says what it used, and the error what was tried."""

from __future__ import annotations

import numpy as np
import pytest

from stages.apps.brush import PatchSampling, brush_from_view

SAMPLING = PatchSampling(count=12, resolution=16)


def _brush(ball, keep: np.ndarray, sampling: PatchSampling = SAMPLING):
    """A brush from the ball's view with its known texels restricted to `keep`."""
    v = ball.view
    alpha = v.alpha * keep
    return brush_from_view(
        ball.mesh, ball.caster, v.texture * alpha[..., None], alpha, v.face_weights, v.image,
        np.random.default_rng(0), sampling,
    )


def _grid(ball) -> tuple[np.ndarray, np.ndarray]:
    t = ball.view.alpha.shape[0]
    return np.mgrid[0:t, 0:t]


def test_a_brush_that_needs_nothing_relaxed_says_so(ball):
    brush = _brush(ball, np.ones_like(ball.view.alpha))
    assert brush.count == 12
    assert brush.info["min_known"] == 0.9 and brush.info["distance"] == 0.25
    assert [a["min_known"] for a in brush.info["attempts"]] == [0.9]


def test_a_dotted_known_region_lowers_min_known(ball):
    rows, cols = _grid(ball)
    dotted = ~((rows % 3 == 0) & (cols % 3 == 0))  # one texel in nine unknown
    brush = _brush(ball, dotted)
    assert brush.info["min_known"] < 0.9 and brush.info["distance"] == 0.25
    tried = [(a["min_known"], a["distance"], a["passed"]) for a in brush.info["attempts"]]
    assert tried[0] == (0.9, 0.25, 0) and tried[-1][2] > 0
    known = brush.known.sum(axis=(1, 2)) / brush.coverage.sum(axis=(1, 2))
    assert known.min() >= brush.info["min_known"] and brush.count >= 1


def test_small_known_islands_bring_the_cameras_closer(ball):
    rows, cols = _grid(ball)
    islands = ((rows % 12) < 8) & ((cols % 12) < 8)  # 8 x 8 known, 4 unknown between
    brush = _brush(ball, islands)
    assert brush.info["distance"] < 0.25 and brush.count >= 1
    distances = {a["distance"] for a in brush.info["attempts"]}
    assert 0.25 in distances and len(brush.info["attempts"]) > 3
    assert brush.info["distance"] in (0.25 * 0.7, 0.25 * 0.5)


def test_when_every_relaxation_fails_the_error_lists_them(ball):
    with pytest.raises(
        ValueError,
        match=r"no sampled patch is 50% covered and known enough: tried min_known 90%, 75%, "
        r"50% at distances 0.25, 0.175, 0.125 \(48 candidates each\).*close_holes",
    ):
        _brush(ball, np.zeros_like(ball.view.alpha))
    # without relaxation steps the brush gives up at once
    strict = PatchSampling(count=12, resolution=16, relax_known=(), relax_distance=())
    with pytest.raises(ValueError, match=r"tried min_known 90% at distances 0.25 \("):
        _brush(ball, np.zeros_like(ball.view.alpha), strict)
    with pytest.raises(ValueError, match="relax_distance factors in"):
        PatchSampling(relax_distance=(1.5,))
