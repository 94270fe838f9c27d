"""UV-space completion baselines: known texels come back bit for bit, every mapped texel is filled
from known texels only, and smooth textures are completed plausibly."""

from __future__ import annotations

import numpy as np
import pytest

from stages.baselines.uv_inpaint import UV_BASELINES, fsr_fill, nearest_fill


def _partial_texture(size: int = 96, dtype=np.float32):
    """A smooth texture, a disc of mapped texels, and its left part known; unknown texels NaN."""
    yy, xx = np.mgrid[0:size, 0:size] / size
    truth = np.stack(
        [0.5 + 0.3 * np.sin(4 * xx), 0.5 + 0.3 * np.cos(3 * yy), 0.3 + 0.2 * xx * yy], axis=2
    ).astype(dtype)
    mapped = (xx - 0.5) ** 2 + (yy - 0.5) ** 2 < 0.18
    known = mapped & (xx < 0.55)
    partial = truth.copy()
    partial[~known] = np.nan
    return truth, partial, known, mapped


@pytest.mark.parametrize("name", sorted(UV_BASELINES))
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_known_texels_unchanged_and_mapped_texels_filled(name, dtype):
    truth, partial, known, mapped = _partial_texture(dtype=dtype)
    completed = UV_BASELINES[name](partial, known, mapped)
    assert completed.shape == partial.shape and completed.dtype == dtype
    assert np.array_equal(completed[known], partial[known])  # bit-identical, NaN-free
    unseen = mapped & ~known
    assert np.isfinite(completed).all()
    assert completed[unseen].min() >= 0.0 and completed[unseen].max() <= 1.0
    # The fill continues a smooth texture: far better than the mid-grey guess.
    error = np.abs(completed[unseen] - truth[unseen]).mean()
    assert error < 0.12
    assert error < 0.7 * np.abs(0.5 - truth[unseen]).mean()


@pytest.mark.parametrize("name", sorted(UV_BASELINES))
def test_values_at_unknown_texels_never_leak_in(name):
    _, partial, known, mapped = _partial_texture(size=48)
    garbage = np.where(known[:, :, None], partial, 1e3).astype(np.float32)
    np.testing.assert_array_equal(
        UV_BASELINES[name](garbage, known, mapped), UV_BASELINES[name](partial, known, mapped)
    )


def test_nearest_fill_copies_the_closest_known_texel():
    texture = np.zeros((5, 5, 3), np.float32)
    known = np.zeros((5, 5), bool)
    known[0, 0], known[4, 4] = True, True
    texture[0, 0], texture[4, 4] = (1.0, 0.0, 0.0), (0.0, 0.0, 1.0)
    completed = nearest_fill(texture, known, np.ones((5, 5), bool))
    assert completed[1, 1].tolist() == [1.0, 0.0, 0.0]
    assert completed[3, 4].tolist() == [0.0, 0.0, 1.0]


def test_fsr_above_max_size_runs_downsampled_and_keeps_known_texels():
    truth, partial, known, mapped = _partial_texture(size=128)
    completed = fsr_fill(partial, known, mapped, max_size=64)
    assert np.array_equal(completed[known], partial[known])
    unseen = mapped & ~known
    assert np.abs(completed[unseen] - truth[unseen]).mean() < 0.15


def test_bad_inputs_raise_with_guidance():
    _, partial, known, mapped = _partial_texture(size=16)
    with pytest.raises(ValueError, match="known has no texel"):
        nearest_fill(partial, np.zeros_like(known), mapped)
    with pytest.raises(ValueError, match=r"mapped must be \(T, T\) = \(16, 16\) bool"):
        nearest_fill(partial, known, mapped.astype(np.uint8))
    with pytest.raises(ValueError, match="decode 8-bit textures to float first"):
        nearest_fill((np.nan_to_num(partial) * 255).astype(np.uint8), known, mapped)
