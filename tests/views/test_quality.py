"""View-quality score: each part reacts to what it measures, the score and the threshold."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.ndimage

from stages.views.quality import keep_views, view_quality


@pytest.fixture(scope="module")
def view():
    """A textured disc covering 38% of a 96 x 96 image."""
    rng = np.random.default_rng(0)
    y, x = np.mgrid[0:96, 0:96]
    mask = (x - 48) ** 2 + (y - 48) ** 2 < 34**2
    texture = 0.1 + 0.4 * scipy.ndimage.gaussian_filter(rng.random((96, 96, 3)), (1, 1, 0))
    texture += 0.4 * ((x // 6 + y // 6) % 2)[..., None]
    return np.where(mask[..., None], texture, 0.05).astype(np.float32), mask


def test_a_good_view_scores_high_with_parts_in_range(view):
    image, mask = view
    q = view_quality(image, mask)
    assert q.coverage == pytest.approx(mask.mean())
    assert q.parts.shape == (3,) and np.all((q.parts >= 0) & (q.parts <= 1))
    assert q.score > 0.9
    assert q.score == pytest.approx(np.prod(q.parts) ** (1 / 3))


def test_each_part_drops_for_its_own_defect(view):
    image, mask = view
    good = view_quality(image, mask)
    blurred = view_quality(scipy.ndimage.gaussian_filter(image, (4, 4, 0)), mask)
    flat = view_quality(np.where(mask[..., None], 0.4, 0.05).repeat(3, axis=2), mask)
    tiny = np.zeros_like(mask)
    tiny[44:52, 44:52] = True
    small = view_quality(image, tiny)
    assert blurred.parts[2] < 0.2 * good.parts[2] and blurred.parts[1] > 0.5
    assert flat.parts[1] == 0.0 and flat.score == 0.0
    assert small.parts[0] == pytest.approx(64 / 96**2 / 0.15)
    assert max(blurred.score, flat.score, small.score) < 0.6 < good.score


def test_keep_views_applies_the_threshold(view):
    image, mask = view
    good = view_quality(image, mask)
    empty = view_quality(image, np.zeros_like(mask))
    assert empty.score == 0.0
    np.testing.assert_array_equal(keep_views([good, empty, good], 0.5), [True, False, True])
    with pytest.raises(ValueError, match=r"threshold must be in \[0, 1\], got 1.5"):
        keep_views([good], 1.5)
