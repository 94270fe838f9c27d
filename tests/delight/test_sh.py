"""SH de-lighting on synthetic views with known albedo, rendered with the procedural `shade`."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from stages.delighting.sh import delight_sh, sh_basis
from stages.views.features import FEATURE_NAMES
from stages.views.noise import fbm, noise_field
from stages.views.procedural import (
    Lighting,
    albedo_at,
    diffuse_irradiance,
    draw_appearance,
    draw_lighting,
    normalise_lighting,
    shade,
)

PALETTE = np.array([[0.6, 0.5, 0.3], [0.15, 0.2, 0.5], [0.7, 0.7, 0.65]])


def _sh_light(sh: np.ndarray) -> Lighting:
    return normalise_lighting(
        Lighting(
            ambient=np.zeros(3, np.float32),
            directions=np.zeros((0, 3), np.float32),
            colours=np.zeros((0, 3), np.float32),
            sh=np.asarray(sh, np.float32),
            specular=0.0,
            shininess=1.0,
        )
    )


# Pure 2nd-order light, brightest towards the camera and up, one colour (the grey fit's model;
# `normalise_lighting` scales each channel's peak to 1, so a uniform tint would cancel anyway).
SH = np.zeros((9, 3))
SH[0] = 1.0
SH[1], SH[2], SH[3] = 0.25, 0.45, -0.15
SH[4], SH[6], SH[8] = 0.05, -0.04, 0.03


def _piecewise_albedo(view, seed: int) -> np.ndarray:
    """Three colours in noise-shaped regions covering 50 / 30 / 20% of the sphere."""
    t = fbm(noise_field(seed), view.normals.reshape(-1, 3) * 3, octaves=3).reshape(view.mask.shape)
    edges = np.quantile(t[view.mask], [0.5, 0.8])
    return PALETTE[np.digitize(t, edges)]


def _procedural_albedo(view, seed: int) -> np.ndarray:
    """A drawn appearance (noise, pattern, palette) with the neutral features of a smooth
    surface: albedo that does not depend on the normal, which no de-lighter could separate."""
    points = view.normals.reshape(-1, 3)
    features = np.tile([0.0, 0.0, 0.0, 0.5, 0.5], (len(points), 1))
    assert features.shape[1] == len(FEATURE_NAMES)
    appearance = draw_appearance(np.random.default_rng(seed))
    return albedo_at(appearance, points, points, features).reshape(view.normals.shape)


def test_sh_basis_is_orthonormal_over_the_sphere():
    n = 200_000
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    phi = np.pi * (1 + 5**0.5) * i
    r = np.sqrt(1 - z * z)
    basis = sh_basis(np.column_stack([r * np.cos(phi), r * np.sin(phi), z]))
    gram = basis.T @ basis * (4 * np.pi / n)
    np.testing.assert_allclose(gram, np.eye(9), atol=2e-3)


def test_uniform_albedo_under_pure_sh_light_is_near_exact(sphere_view):
    albedo = np.where(sphere_view.mask[..., None], [0.5, 0.4, 0.3], 0.0)
    lighting = _sh_light(SH)
    image = shade(albedo, sphere_view.normals, sphere_view.view_dirs, sphere_view.mask, lighting, 0)
    delit = delight_sh(image, sphere_view.normals, sphere_view.mask)
    m = sphere_view.mask
    assert delit.valid
    assert np.abs(delit.albedo[m] - albedo[m]).max() < 2e-3
    true_shading = diffuse_irradiance(sphere_view.normals[m], lighting)
    np.testing.assert_allclose(delit.shading[m], true_shading, atol=2e-3)
    assert delit.sh_coefficients.shape == (9, 3) and delit.confidence[m].min() > 0.99


def test_albedo_edges_do_not_bias_the_fit(sphere_view):
    """Three albedo regions under pure SH light: the robust fit locks onto the largest and
    recovers all of them; a plain least-squares fit (same scale rule) does not."""
    m = sphere_view.mask
    albedo = _piecewise_albedo(sphere_view, 0)
    image = shade(albedo, sphere_view.normals, sphere_view.view_dirs, m, _sh_light(SH), 0)
    robust = delight_sh(image, sphere_view.normals, m)
    basis = sh_basis(sphere_view.normals[m])
    plain_shading = basis @ np.linalg.lstsq(basis, image[m], rcond=None)[0]
    plain = np.clip(image[m] / (plain_shading / np.percentile(plain_shading, 99, axis=0)), 0, 1)
    robust_error = np.abs(robust.albedo[m] - albedo[m]).mean()
    # The residual error is the scale (the 99th-percentile rule, and the brightest normal lies
    # outside the dominant region): 0.0066 measured.
    assert robust_error < 0.01
    assert np.abs(plain - albedo[m]).mean() > 5 * robust_error  # 0.052 measured


@pytest.mark.parametrize("make_albedo", [_piecewise_albedo, _procedural_albedo])
def test_delit_error_is_at_least_3x_lower_than_the_lit_images(sphere_view, make_albedo):
    """Eight views, each with its own albedo and a drawn lighting (key light within 60 degrees
    of the camera, fills, ambient, SH sky; specular off: the model is Lambertian). Statistic:
    mean |albedo error| over the mask, pooled over the views, lit image vs de-lit albedo."""
    m = sphere_view.mask
    lit_errors, delit_errors = [], []
    for seed in range(8):
        albedo = make_albedo(sphere_view, seed)
        lighting = draw_lighting(np.random.default_rng(100 + seed), toward=np.array([0, 0, 1.0]))
        lighting = dataclasses.replace(lighting, specular=0.0)
        image = shade(albedo, sphere_view.normals, sphere_view.view_dirs, m, lighting, 0.0)
        delit = delight_sh(image, sphere_view.normals, m)
        lit_errors.append(np.abs(image[m] - albedo[m]).mean())
        delit_errors.append(np.abs(delit.albedo[m] - albedo[m]).mean())
    ratio = np.mean(lit_errors) / np.mean(delit_errors)
    assert ratio >= 3.0, f"pooled error ratio {ratio:.2f}"
    assert min(np.array(lit_errors) / np.array(delit_errors)) > 1.5


def test_saturated_albedo_is_delit_in_every_view(sphere_view):
    """Regression: a per-channel fit followed the texture in a channel that is nearly black
    (four of the smoke urchin's 24 views came out worse than the lit image). Orange noise albedo
    whose blue channel (0.005-0.065) carries its own texture, under eight drawn lightings: every
    view's de-lit error stays below 0.025 (the per-channel fit reached 0.048 in view 3; the grey
    fit's worst is about 0.015)."""
    m, normals = sphere_view.mask, sphere_view.normals
    t, t2 = (np.clip(fbm(noise_field(seed), normals.reshape(-1, 3) * scale, octaves=4)
                     .reshape(m.shape) * 0.5 + 0.5, 0, 1) for seed, scale in [(3, 4), (9, 6)])
    albedo = np.dstack([0.6 + 0.3 * t, 0.1 + 0.3 * t, 0.005 + 0.06 * t2]) * m[..., None]
    for seed in range(8):
        lighting = draw_lighting(np.random.default_rng(200 + seed), toward=np.array([0, 0, 1.0]))
        lighting = dataclasses.replace(lighting, specular=0.0)
        image = shade(albedo, normals, sphere_view.view_dirs, m, lighting, 0.0)
        delit = delight_sh(image, normals, m)
        lit_error = np.abs(image[m] - albedo[m]).mean()
        delit_error = np.abs(delit.albedo[m] - albedo[m]).mean()
        assert delit.valid and delit_error < min(0.025, lit_error / 2), (seed, delit_error)


def test_confidence_is_zero_in_deep_shadow_on_clipped_pixels_and_off_the_mask(sphere_view):
    m, normals = sphere_view.mask, sphere_view.normals
    lighting = normalise_lighting(
        Lighting(
            ambient=np.full(3, 0.01, np.float32),
            directions=np.array([[0.6, 0.0, 0.8]], np.float32),
            colours=np.ones((1, 3), np.float32),
            sh=np.zeros((9, 3), np.float32),
            specular=0.0,
            shininess=1.0,
        )
    )
    albedo = np.where(m[..., None], 0.6, 0.0).repeat(3, axis=2)
    albedo[60:68, 98:106] = 1.0  # white where the light hits head-on: saturates
    image = shade(albedo, normals, sphere_view.view_dirs, m, lighting, 0.0)
    delit = delight_sh(image, normals, m)
    clipped = image.max(axis=2) >= 0.98
    assert clipped.sum() > 20 and np.all(delit.confidence[clipped] == 0)
    assert np.all(delit.confidence[~m] == 0) and np.all(delit.albedo[~m] == 0)
    shadow = m & (normals @ np.array([0.6, 0.0, 0.8]) < -0.05)  # ambient only
    assert shadow.sum() > 500 and delit.confidence[shadow].max() == 0.0
    lit = m & (normals @ np.array([0.6, 0.0, 0.8]) > 0.5) & ~clipped
    assert delit.confidence[lit].min() == 1.0


def test_degenerate_views_come_back_invalid(sphere_view):
    empty = np.zeros_like(sphere_view.mask)
    delit = delight_sh(np.zeros(sphere_view.normals.shape), sphere_view.normals, empty)
    assert not delit.valid and delit.albedo.max() == 0 and delit.confidence.max() == 0
    assert delit.shading is None and delit.sh_coefficients is None


def test_shapes_are_checked(sphere_view):
    with pytest.raises(ValueError, match=r"mask must be \(H, W\) = \(128, 128\), got \(4, 4\)"):
        delight_sh(sphere_view.normals, sphere_view.normals, np.ones((4, 4), bool))
    with pytest.raises(ValueError, match=r"image must be \(H, W, 3\) linear RGB"):
        delight_sh(sphere_view.mask, sphere_view.normals, sphere_view.mask)
