"""Procedural appearance, lighting and shading: geometry correlation, determinism, prompt
steering, normalisation and the shading model."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from stages.io.images import srgb_to_linear
from stages.views.colour import luminance
from stages.views.features import surface_features
from stages.views.procedural import (
    Lighting,
    albedo_at,
    appearance_from_prompt,
    diffuse_irradiance,
    draw_appearance,
    draw_lighting,
    normalise_lighting,
    shade,
)
from stages.views.prompts import COLOURS

SEEDS = range(12)


@pytest.fixture(scope="module")
def fish_features(fish):
    return surface_features(fish, np.random.default_rng(0)).as_matrix()


def _multiple_r(y: np.ndarray, x: np.ndarray) -> float:
    """Correlation between y and its least-squares fit from the columns of x (with intercept)."""
    design = np.column_stack([x, np.ones(len(x))])
    beta, *_ = np.linalg.lstsq(design, y, rcond=None)
    return float(np.corrcoef(design @ beta, y)[0, 1])


def test_albedo_correlates_with_geometry_and_a_shuffled_control_does_not(fish, fish_features):
    """Statistic: over 12 appearance seeds on the fish, |Pearson r| between albedo luminance and
    fine convexity, and the multiple correlation R of luminance on all 5 features; the control
    pairs each vertex's albedo with another vertex's features (a fixed permutation)."""
    shuffled = fish_features[np.random.default_rng(99).permutation(len(fish_features))]
    r_conv, r_conv_control, r_all, r_all_control = [], [], [], []
    for seed in SEEDS:
        appearance = draw_appearance(np.random.default_rng(seed))
        y = luminance(albedo_at(appearance, fish.vertices, fish.vertex_normals, fish_features))
        r_conv.append(abs(np.corrcoef(y, fish_features[:, 0])[0, 1]))
        r_conv_control.append(abs(np.corrcoef(y, shuffled[:, 0])[0, 1]))
        r_all.append(_multiple_r(y, fish_features))
        r_all_control.append(_multiple_r(y, shuffled))
    assert np.mean(r_conv) > 0.4 and np.mean(r_conv_control) < 0.03
    assert np.mean(r_all) > 0.5 and np.mean(r_all_control) < 0.06
    assert min(r_all) > 0.2  # every appearance follows the geometry, not just most


def test_same_seed_gives_identical_arrays(fish, fish_features):
    a = draw_appearance(np.random.default_rng(5))
    b = draw_appearance(np.random.default_rng(5))
    args = (fish.vertices, fish.vertex_normals, fish_features)
    np.testing.assert_array_equal(albedo_at(a, *args), albedo_at(b, *args))
    assert a.as_dict() == b.as_dict()
    la, lb = draw_lighting(np.random.default_rng(5)), draw_lighting(np.random.default_rng(5))
    assert la.as_dict() == lb.as_dict()


def test_albedo_shape_dtype_and_range(fish, fish_features):
    albedo = albedo_at(
        draw_appearance(np.random.default_rng(3)), fish.vertices, fish.vertex_normals, fish_features
    )
    assert albedo.shape == (len(fish.vertices), 3) and albedo.dtype == np.float32
    assert albedo.min() >= 0.0 and albedo.max() <= 1.0
    assert luminance(albedo).std() > 0.01


def test_different_prompts_give_different_appearances_and_follow_their_words():
    cobalt = "A cow in cobalt blue brushed steel, marked with faint stripes, lightly weathered."
    ivory = "A cow in ivory porcelain, dotted with fine speckles, pristine and clean."
    a, b = appearance_from_prompt(cobalt, 0), appearance_from_prompt(ivory, 0)
    assert a.material == "metal" and a.pattern == "stripes"
    assert b.material == "glazed" and b.pattern == "spots"
    expected = srgb_to_linear(
        np.array([int(COLOURS["cobalt blue"][i : i + 2], 16) for i in (0, 2, 4)]) / 255
    )
    assert np.any(np.all(np.isclose(a.palette, expected, atol=1e-5), axis=1))
    assert not np.array_equal(a.palette, b.palette)
    # Same prompt and base seed: same appearance; another base seed: another one.
    assert appearance_from_prompt(cobalt, 0).as_dict() == a.as_dict()
    assert appearance_from_prompt(cobalt, 1).as_dict() != a.as_dict()


def test_palette_is_sorted_dark_to_light_with_contrast():
    for seed in SEEDS:
        palette = draw_appearance(np.random.default_rng(seed)).palette
        lum = luminance(palette)
        assert 2 <= len(palette) <= 4 and np.all(np.diff(lum) >= 0)
        assert lum[0] <= 0.5 * lum[-1] + 1e-6
        assert json.dumps(draw_appearance(np.random.default_rng(seed)).as_dict())


def test_bad_appearance_arguments_are_refused(fish, fish_features):
    with pytest.raises(ValueError, match="material must be one of"):
        draw_appearance(np.random.default_rng(0), material="glass")
    with pytest.raises(ValueError, match=r"features must be \(N, 5\)"):
        albedo_at(
            draw_appearance(np.random.default_rng(0)),
            fish.vertices,
            fish.vertex_normals,
            fish_features[:, :3],
        )


def test_lighting_is_normalised_and_key_light_faces_the_camera():
    sphere = np.random.default_rng(0).standard_normal((20000, 3))
    sphere /= np.linalg.norm(sphere, axis=1, keepdims=True)
    toward = np.array([0.0, 0.0, 1.0])
    for seed in SEEDS:
        lighting = draw_lighting(np.random.default_rng(seed), toward=toward)
        peak = diffuse_irradiance(sphere, lighting).max(axis=0)
        np.testing.assert_allclose(peak, 1.0, atol=0.01)
        assert lighting.directions[0] @ toward >= np.cos(np.radians(60)) - 1e-6
        assert json.loads(json.dumps(lighting.as_dict()))["specular"] == lighting.specular


def _sphere_view(size: int = 64):
    y, x = np.mgrid[0:size, 0:size]
    u, v = (x + 0.5) / size * 2 - 1, 1 - (y + 0.5) / size * 2
    mask = u * u + v * v < 0.95
    normals = np.dstack([u, v, np.sqrt(np.clip(1 - u * u - v * v, 0, 1))]) * mask[..., None]
    view = np.zeros_like(normals)
    view[..., 2] = 1.0
    return normals, view, mask


def test_shade_is_albedo_times_irradiance_over_a_background():
    normals, view, mask = _sphere_view()
    lighting = dataclasses.replace(draw_lighting(np.random.default_rng(1)), specular=0.0)
    albedo = np.full(normals.shape, 0.5)
    background = np.array([0.1, 0.2, 0.3])
    image = shade(albedo, normals, view, mask, lighting, background)
    assert image.dtype == np.float32 and image.shape == normals.shape
    np.testing.assert_allclose(image[~mask], np.broadcast_to(background, image[~mask].shape))
    expected = np.clip(0.5 * diffuse_irradiance(normals[mask], lighting), 0, 1)
    np.testing.assert_allclose(image[mask], expected, atol=1e-6)


def test_specular_peaks_at_the_mirror_direction_and_output_is_clipped():
    normals, view, mask = _sphere_view()
    lighting = normalise_lighting(
        Lighting(
            ambient=np.full(3, 0.1, np.float32),
            directions=np.array([[0.0, 0.0, 1.0]], np.float32),
            colours=np.ones((1, 3), np.float32),
            sh=np.zeros((9, 3), np.float32),
            specular=1.0,
            shininess=50.0,
        )
    )
    dark = np.full(normals.shape, 0.2)
    image = shade(dark, normals, view, mask, lighting, np.zeros(3))
    centre = image[32, 32]
    assert centre.max() == 1.0  # 0.2 diffuse + ~1 specular, clipped
    assert image[mask].min() >= 0.0
    edge = image[32, 4]  # grazing: no highlight, little diffuse
    assert edge.max() < 0.2
    with pytest.raises(ValueError, match="mask must be"):
        shade(dark, normals, view, mask[:10], lighting, np.zeros(3))
