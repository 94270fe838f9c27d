"""Closing the pixel-sized holes of views coarser than the texture: the measured footprint, which
holes close (small, inside one chart), what they are filled with, and fine views left alone."""

from __future__ import annotations

import numpy as np
import pytest

from stages.geometry.backproject import (
    PartialTexture,
    TexelSurface,
    backproject,
    chart_labels,
    close_holes,
    texel_surface,
)
from stages.geometry.cameras import Camera
from stages.geometry.raycast import RayCaster, render_gbuffer
from stages.geometry.uvraster import rasterize_uv
from tests.geometry.render_meshes import grid_plane

T = 64  # texture side of the synthetic two-chart scene
GUTTER = 31  # unmapped column between chart A (columns 0-30) and chart B (32-63)


def _two_charts() -> TexelSurface:
    """Texels of a (64, 64) texture with two charts side by side and a one-texel gutter (only
    `size` and `index` matter to close_holes)."""
    mapped = np.ones((T, T), dtype=bool)
    mapped[:, GUTTER] = False
    index = np.flatnonzero(mapped)
    zeros = np.zeros((3, len(index)), dtype=np.float32)
    return TexelSurface(T, index, zeros, zeros, zeros[0], zeros[0])


def _scene(footprint: float = 3.0) -> tuple[PartialTexture, dict[str, tuple[slice, slice]]]:
    """Chart A holds a colour ramp (blue 0), chart B is blue; some texels are unknown."""
    rows, cols = np.mgrid[0:T, 0:T].astype(np.float32)
    texture = np.stack([cols / T, rows / T, np.zeros_like(rows)], axis=-1)
    texture[:, GUTTER + 1 :] = (0.0, 0.0, 1.0)
    regions = {
        "small": (slice(10, 13), slice(5, 8)),  # 3 x 3 in chart A
        "at_gutter": (slice(10, 13), slice(28, 31)),  # 3 x 3 in chart A, touching the gutter
        "tiny_b": (slice(20, 22), slice(40, 42)),  # 2 x 2 in chart B
        "large": (slice(30, 42), slice(4, 16)),  # 12 x 12 in chart A: more than a footprint
        "beyond": (slice(0, T), slice(50, T)),  # chart B past a silhouette: a wide band
    }
    alpha = np.ones((T, T), dtype=np.float32)
    alpha[:, GUTTER] = 0.0
    for r, c in regions.values():
        alpha[r, c] = 0.0
    texture *= alpha[..., None]
    weight = 0.5 * alpha
    return PartialTexture(texture, alpha, weight, footprint), regions


def test_only_holes_of_about_a_footprint_close_and_only_from_their_own_chart():
    texels = _two_charts()
    partial, regions = _scene()
    closed = close_holes(partial, texels)
    alpha = closed.alpha
    for name in ("small", "at_gutter", "tiny_b"):
        assert np.all(alpha[regions[name]] == 1.0), name
    assert np.all(alpha[regions["large"]] == 0.0)
    # the band beyond the silhouette does not grow, not even the texels next to known ones
    assert np.all(alpha[regions["beyond"]] == 0.0)
    # unmapped texels stay empty and nothing else changed
    assert np.all(alpha[:, GUTTER] == 0.0) and np.all(closed.texture[:, GUTTER] == 0.0)
    changed = alpha != partial.alpha
    for name in ("small", "at_gutter", "tiny_b"):
        changed[regions[name]] = False
    assert not changed.any()
    # values: chart B's blue never leaks into chart A across the gutter, and the other way
    assert np.all(closed.texture[regions["at_gutter"]][..., 2] == 0.0)
    np.testing.assert_allclose(closed.texture[regions["tiny_b"]], [[[0.0, 0.0, 1.0]] * 2] * 2)
    # a ramp is filled close to its own value (within a texel's step)
    rows, cols = np.mgrid[regions["small"]].astype(np.float32)
    np.testing.assert_allclose(closed.texture[regions["small"]][..., 0], cols / T, atol=1.5 / T)
    np.testing.assert_allclose(closed.texture[regions["small"]][..., 1], rows / T, atol=1.5 / T)
    np.testing.assert_allclose(closed.weight[alpha > 0], 0.5, atol=1e-6)
    assert closed.footprint == partial.footprint


def test_closed_texels_keep_their_own_samples_when_there_are_some():
    texels = _two_charts()
    partial, regions = _scene()
    samples_alpha = np.zeros((T, T), dtype=np.float32)
    samples_alpha[regions["small"]] = 1.0
    samples_alpha[regions["large"]] = 1.0  # not closed: its sample is not used
    samples = PartialTexture(
        np.full((T, T, 3), 0.25, np.float32), samples_alpha, np.full((T, T), 0.75, np.float32)
    )
    closed = close_holes(partial, texels, chart_labels(texels), samples)
    np.testing.assert_array_equal(closed.texture[regions["small"]], 0.25)
    np.testing.assert_array_equal(closed.weight[regions["small"]], 0.75)
    assert np.all(closed.texture[regions["at_gutter"]] != 0.25)  # no sample: neighbours' mean
    assert np.all(closed.alpha[regions["large"]] == 0.0)


def test_views_as_fine_as_the_texture_are_left_as_they_are():
    texels = _two_charts()
    partial, _ = _scene(footprint=1.2)
    assert close_holes(partial, texels) is partial
    with pytest.raises(ValueError, match=r"charts must be \(64, 64\)"):
        close_holes(_scene()[0], texels, np.zeros((8, 8), np.int32))


def test_charts_are_told_apart_by_a_gutter():
    labels = chart_labels(_two_charts())
    assert labels[:, GUTTER].max() == 0
    a, b = np.unique(labels[:, :GUTTER]), np.unique(labels[:, GUTTER + 1 :])
    assert len(a) == 1 and len(b) == 1 and a[0] != b[0] and min(a[0], b[0]) > 0


def test_the_footprint_is_measured_from_the_projection():
    """A plane of side 1 seen head-on from distance 2 (fov 0.5 rad) into a 256^2 texture: a
    32 px view has pixels 2 * 2 tan(0.25) / 32 of a unit wide, 8.2 texels; a 512 px view is
    finer than the texture."""
    plane = grid_plane(n=4)
    texels = texel_surface(plane, rasterize_uv(plane, 256))
    caster = RayCaster(plane)
    footprints = {}
    for res in (32, 512):
        cam = Camera((0, 0, 2.0), (0, 0, 0), (0, 1, 0), 0.5, res, res)
        image = np.ones((res, res), dtype=np.float32)
        part = backproject(texels, cam, render_gbuffer(plane, cam, caster), image)
        footprints[res] = part.footprint
    expected = 2 * 2 * np.tan(0.25) / 32 * 256
    assert abs(footprints[32] - expected) < 0.1 * expected, footprints
    assert footprints[512] == 1.0
