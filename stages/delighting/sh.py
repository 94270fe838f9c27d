"""Default de-lighting: fit 2nd-order spherical-harmonic shading to a view with known normals,
robustly, and divide it out.

Model: image = albedo x shading(normal), with one grey shading for the three channels,
shading(n) = sh_basis(n) @ c, nine coefficients (Ramamoorthi & Hanrahan 2001: order 2 holds about
99% of the energy of diffuse irradiance), fitted to the luminance. One shading for all channels is
the classic intrinsic-image assumption (Retinex): a per-channel fit is ill-posed on saturated
albedo, where one channel is nearly black and its fit follows the texture instead of the light
(on the smoke urchin's 24 views a per-channel fit left four views with a mean albedo error of
0.14, worse than the lit image; the grey fit's worst view is 0.04). The fit uses every masked
pixel that is neither clipped nor nearly black. Where the fit is right, log(image / fit) is
log(albedo) up to a constant, so pixels of one albedo form a tight cluster; the fit is
iteratively reweighted (Tukey biweight of each pixel's distance from the densest,
brightness-weighted cluster), so regions whose albedo differs from the dominant one drop out
instead of bending the shading, and dark regions (least information) do not lead.

Albedo scale: the image alone cannot tell a dark object under bright light from a bright one under
dim light, nor tinted light from tinted albedo. The fitted shading is therefore scaled so that its
99th percentile over the fit's inliers (robust weight > 0.5) is 1: the best-lit visible part of
the view shows its albedo, and the light is white (a percentile, not the maximum, so an overshoot
of the fit at a few grazing normals does not brighten the whole albedo). `stages.views.procedural.
draw_lighting` normalises its lights the same way (brightest irradiance over the sphere 1 per
channel), so procedural views de-light to their true albedo, within about 1%, whenever the
brightest direction faces the camera.

Limits: the model is Lambertian and its light has one colour: lights of different colours from
different directions leave their colour variation in the albedo. Specular highlights stay in the
albedo (brighter), and a strong, broad highlight on a dark albedo can capture the fit; smooth
albedo variation that is a function of the normal alone (e.g. darker towards the bottom of a
sphere) is indistinguishable from lighting and is removed with it.
"""

from __future__ import annotations

import numpy as np

from stages.delighting import DelitView
from stages.views.colour import luminance

# Real SH basis constants, bands 0-2.
_Y00 = 0.282095
_Y1 = 0.488603
_Y2 = 1.092548
_Y20 = 0.315392
_Y22 = 0.546274


def sh_basis(normals: np.ndarray) -> np.ndarray:
    """Real spherical-harmonic basis up to order 2.

    normals : (..., 3) float unit vectors (x, y, z) in any frame
    returns (..., 9) float64 in the order Y00, Y1-1 (y), Y10 (z), Y11 (x), Y2-2 (xy), Y2-1 (yz),
            Y20 (3z^2 - 1), Y21 (xz), Y22 (x^2 - y^2)
    """
    n = np.asarray(normals, dtype=np.float64)
    if n.shape[-1:] != (3,):
        raise ValueError(f"normals must be (..., 3), got {n.shape}")
    x, y, z = n[..., 0], n[..., 1], n[..., 2]
    return np.stack(
        [
            np.full_like(x, _Y00),
            _Y1 * y,
            _Y1 * z,
            _Y1 * x,
            _Y2 * x * y,
            _Y2 * y * z,
            _Y20 * (3.0 * z * z - 1.0),
            _Y2 * x * z,
            _Y22 * (x * x - y * y),
        ],
        axis=-1,
    )


def delight_sh(
    image: np.ndarray,
    normals: np.ndarray,
    mask: np.ndarray,
    *,
    iterations: int = 30,
    bandwidth: float = 0.1,
    scale_floor: float = 0.08,
    tukey_c: float = 4.685,
    clip_level: float = 0.98,
    dark_level: float = 0.01,
    shadow_range: tuple[float, float] = (0.05, 0.2),
    min_pixels: int = 64,
    max_fit_pixels: int = 50_000,
) -> DelitView:
    """De-light one view by a robust 2nd-order SH shading fit.

    image        : (H, W, 3) float, linear RGB in [0, 1]
    normals      : (H, W, 3) float unit normals (any frame: the coefficients come out in it, e.g.
                   the camera frame of R_g's normal buffer); ignored outside the mask
    mask         : (H, W) bool, pixels on the object
    iterations   : reweighting rounds (stops early once the weights settle)
    bandwidth    : width of the dominant-mode search on log ratios (0.1: about 10%)
    scale_floor  : least robust scale of the log ratios around the mode, so pixels within about
                   tukey_c * scale_floor (0.37: +-45%) of the dominant albedo keep some weight
                   and the order-2 model's own error is not taken for an albedo edge
    tukey_c      : Tukey biweight cut-off in robust scales
    clip_level   : pixels with any channel at or above it are clipped highlights (not fitted)
    dark_level   : pixels with luminance below it carry no shading information (not fitted;
                   confidence ramps from 0 there to 1 at 3 x dark_level)
    shadow_range : normalised shading luminance where confidence ramps from 0 to 1
    min_pixels   : fewer fittable pixels than this give `valid=False`
    max_fit_pixels : larger views fit every k-th fittable pixel (row-major), k the least that
                   keeps at most this many (9 coefficients need far fewer)
    returns DelitView with albedo, confidence, shading and sh_coefficients (scaled as the module
            docstring says); confidence is 0 in deep shadow, on clipped pixels and off the mask
    """
    image = np.asarray(image, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    mask = np.asarray(mask, dtype=bool)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image must be (H, W, 3) linear RGB, got {image.shape}")
    if normals.shape != image.shape:
        raise ValueError(f"normals must match the image, {image.shape}, got {normals.shape}")
    if mask.shape != image.shape[:2]:
        raise ValueError(f"mask must be (H, W) = {image.shape[:2]}, got {mask.shape}")

    # 1. Pixels that carry shading: on the mask, unclipped, not black, with a usable normal.
    length = np.linalg.norm(normals, axis=2)
    unit = normals / np.maximum(length, 1e-12)[..., None]
    clipped = mask & (image.max(axis=2) >= clip_level)
    fit = mask & ~clipped & (luminance(image) > dark_level) & (np.abs(length - 1.0) < 0.1)
    h, w = mask.shape
    if fit.sum() < min_pixels:
        return _invalid(h, w)

    # 2. Robust fit: weighted least squares, reweighted by the Tukey biweight of each pixel's
    #    distance from the brightness-weighted dominant mode of the log ratios image / fit.
    stride = -(-int(fit.sum()) // max_fit_pixels)  # every stride-th fittable pixel
    basis = sh_basis(unit[fit][::stride])
    values = image[fit][::stride]
    brightness = luminance(values)
    weights = np.ones(len(values))
    for _ in range(iterations):
        coefficients = _weighted_fit(basis, brightness, weights)
        fitted = np.maximum(basis @ coefficients, 1e-6)[:, None]
        ratio = np.log(values + 1e-6) - np.log(fitted)
        distance = np.linalg.norm(ratio - _dominant_mode(ratio, brightness, bandwidth), axis=1)
        near = distance[distance < 3 * bandwidth]
        scale = max(1.4826 * np.median(near) if len(near) else np.inf, scale_floor)
        u = np.minimum(distance / (tukey_c * scale), 1.0)
        new_weights = (1.0 - u * u) ** 2
        settled = np.abs(new_weights - weights).max() < 1e-3
        weights = new_weights
        if settled or weights.sum() < min_pixels:
            break
    if weights.sum() < min_pixels:
        return _invalid(h, w)
    coefficients = _weighted_fit(basis, brightness, weights)

    # 3. Fix the scale: the fitted shading's 99th percentile over the inliers is 1.
    peak = np.percentile(basis[weights > 0.5] @ coefficients, 99)
    if peak <= 0:
        return _invalid(h, w)
    coefficients = np.repeat((coefficients / peak)[:, None], 3, axis=1)
    shading = np.zeros_like(image)
    shading[mask] = np.maximum(sh_basis(unit[mask]) @ coefficients, 0.0)

    # 4. Divide it out; confidence falls to 0 in deep shadow and on clipped pixels.
    albedo = np.zeros_like(image)
    albedo[mask] = np.clip(image[mask] / np.maximum(shading[mask], 1e-3), 0.0, 1.0)
    lo, hi = shadow_range
    lit = _smoothstep((luminance(shading) - lo) / (hi - lo))
    exposed = _smoothstep((luminance(image) - dark_level) / (2.0 * dark_level))
    confidence = np.where(mask & ~clipped, lit * exposed, 0.0)
    return DelitView(
        albedo=albedo.astype(np.float32),
        confidence=confidence.astype(np.float32),
        valid=True,
        shading=shading.astype(np.float32),
        sh_coefficients=coefficients.astype(np.float32),
    )


def _dominant_mode(ratio: np.ndarray, brightness: np.ndarray, bandwidth: float) -> np.ndarray:
    """(3,) the densest cluster of per-pixel log ratios (n, 3), pixels weighted by brightness:
    the heaviest cell of a grid of side 2 * bandwidth, refined by Gaussian mean shift."""
    cells = np.floor(ratio / (2 * bandwidth)).astype(np.int64)
    cells -= cells.min(axis=0)
    extent = cells.max(axis=0) + 1
    key = (cells[:, 0] * extent[1] + cells[:, 1]) * extent[2] + cells[:, 2]
    _, cell = np.unique(key, return_inverse=True)
    mode = ratio[cell == np.argmax(np.bincount(cell, weights=brightness))].mean(axis=0)
    for _ in range(10):
        kernel = brightness * np.exp(-0.5 * np.sum((ratio - mode) ** 2, axis=1) / bandwidth**2)
        if kernel.sum() <= 0:
            break
        mode = kernel @ ratio / kernel.sum()
    return mode


def _weighted_fit(basis: np.ndarray, values: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """(9,) ridge-stabilised weighted least-squares coefficients (a tiny ridge keeps narrow
    normal ranges, e.g. a flat view, solvable; their unseen directions are never evaluated)."""
    bw = basis * weights[:, None]
    gram = bw.T @ basis
    ridge = 1e-8 * np.trace(gram) + 1e-12
    return np.linalg.solve(gram + ridge * np.eye(9), bw.T @ values)


def _smoothstep(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def _invalid(h: int, w: int) -> DelitView:
    return DelitView(
        albedo=np.zeros((h, w, 3), np.float32),
        confidence=np.zeros((h, w), np.float32),
        valid=False,
    )
