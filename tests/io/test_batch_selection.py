"""Training batch selection (stages.dataset.shards): random, or an anchor with its geometric
matches that do not overlap it."""

from __future__ import annotations

import numpy as np
import pytest

from stages.dataset.shards import (
    ViewPatches,
    geometry_descriptors,
    geometry_picks,
    pick_patches,
    prior_allowed,
)

SIDE = 32


def _normals(kind: str, rng: np.random.Generator) -> np.ndarray:
    """(SIDE, SIDE, 3) unit normals: flat, or bumps of a short or a long period."""
    y, x = np.mgrid[:SIDE, :SIDE] / SIDE
    phase = rng.uniform(0, 2 * np.pi)
    period = {"flat": None, "fine": 4.0, "coarse": 1.0}[kind]
    if period is None:
        gx = gy = np.zeros_like(x)
    else:
        gx = 0.6 * np.cos(2 * np.pi * x * period + phase)
        gy = 0.6 * np.sin(2 * np.pi * y * period + phase)
    n = np.stack([-gx, -gy, np.ones_like(x)], -1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def _view(kinds: list[str], points: np.ndarray) -> ViewPatches:
    rng = np.random.default_rng(0)
    count = len(kinds)
    zeros = np.zeros((count, SIDE, SIDE, 3), np.float16)
    return ViewPatches(
        albedo=zeros, known=np.ones((count, SIDE, SIDE), np.uint8),
        coverage=np.ones((count, SIDE, SIDE), np.uint8),
        normals=np.stack([_normals(k, rng) for k in kinds]).astype(np.float16),
        positions=zeros, prior=zeros, features=np.zeros((count, SIDE, SIDE, 5), np.float16),
        reference=np.zeros((8, 8, 3), np.float32),
        metas=[{"point": p.tolist(), "distance": 0.25, "fov": 0.5} for p in points])


def test_descriptors_do_not_change_under_a_quarter_turn_of_the_patch():
    rng = np.random.default_rng(1)
    normals = np.stack([_normals(k, rng) for k in ("flat", "fine", "coarse", "fine")])
    coverage = np.ones(normals.shape[:3])
    coverage[1, :8] = 0
    turned = np.rot90(normals, 1, axes=(1, 2)).copy()
    turned[..., :2] = np.stack([-turned[..., 1], turned[..., 0]], -1)  # the frame turns too
    a = geometry_descriptors(normals, coverage)
    b = geometry_descriptors(turned, np.rot90(coverage, 1, axes=(1, 2)))
    assert a.shape == (4, 13)
    np.testing.assert_allclose(a, b, atol=1e-9)
    assert np.linalg.norm(a[1] - a[3]) < np.linalg.norm(a[1] - a[2])  # fine is near fine


def test_a_geometry_batch_is_the_anchor_and_its_matches_apart_from_it():
    # patches 0-5 fine bumps, 6-11 coarse, 12-17 flat; 0-2 lie on one spot, the rest apart
    kinds = ["fine"] * 6 + ["coarse"] * 6 + ["flat"] * 6
    points = np.array([[i, 0.0, 0.0] for i in range(18)])
    points[:3] = 0.0
    view = _view(kinds, points)
    anchors = set()
    for seed in range(40):
        picks = geometry_picks(view, np.random.default_rng(seed), 4)
        anchor = int(np.random.default_rng(seed).integers(18))  # the first draw
        anchors.add(anchor)
        assert anchor in picks and len(picks) == 4 and np.all(np.diff(picks) > 0)
        assert {kinds[i] for i in picks} == {kinds[anchor]}  # three more of its kind lie apart
        if anchor < 3:
            assert not set(range(3)) - {anchor} & set(picks.tolist())  # overlapping: left out
    assert anchors & {0, 1, 2}
    # the same generator state gives the same batch; random selection keeps its old draw
    np.testing.assert_array_equal(geometry_picks(view, np.random.default_rng(3), 4),
                                  geometry_picks(view, np.random.default_rng(3), 4))
    np.testing.assert_array_equal(pick_patches(view, np.random.default_rng(3), 4, "random"),
                                  np.sort(np.random.default_rng(3).choice(18, 4, replace=False)))


def test_a_small_view_fills_the_batch_and_a_bad_selection_is_named():
    view = _view(["fine", "coarse", "flat"], np.zeros((3, 3)))  # all overlap each other
    picks = geometry_picks(view, np.random.default_rng(0), 5)
    assert len(picks) == 5 and set(picks.tolist()) <= {0, 1, 2}
    with pytest.raises(ValueError, match=r"unknown batch selection 'nearest'.*random"):
        pick_patches(view, np.random.default_rng(0), 4, "nearest")


def test_the_prior_of_a_batch_never_comes_from_the_batch_or_an_overlapping_patch():
    points = np.array([[0.0, 0, 0], [0.1, 0, 0], [1.0, 0, 0], [2.0, 0, 0], [3.0, 0, 0]])
    view = _view(["fine"] * 5, points)  # half-widths 0.064: patches 0 and 1 overlap
    allowed = prior_allowed(view, np.array([0, 3]))
    np.testing.assert_array_equal(allowed, [[False, False, True, False, True],
                                            [False, True, True, False, True]])
