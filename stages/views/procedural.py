"""Procedural appearance and lighting: the default view generator's ground truth.

An `Appearance` (palette, material kind, noise, weights of geometry terms, optional pattern) is
drawn from a generator, optionally steered by a prompt's words. `albedo_at` turns it into albedo
at any surface points from their geometry features (stages.views.features), so the texture
follows the geometry the way scales, bumps and creases do: bump tops take one end of the palette,
creases the other, cavities collect dirt, noise mottles it all. The albedo depends on the surface
point only, never on a view, so the ground truth is known everywhere.

A `Lighting` (ambient, directional lights, 2nd-order SH environment, optional Blinn-Phong
specular) is drawn separately, and `shade` renders albedo x diffuse shading + specular over a
background.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np

from stages.delighting.sh import sh_basis
from stages.io.images import srgb_to_linear
from stages.views.colour import luminance
from stages.views.features import FEATURE_NAMES, centre
from stages.views.noise import NoiseField, cellular_noise, fbm, gradient_noise, noise_field
from stages.views.prompts import appearance_seed, prompt_hints

PATTERNS = ("none", "spots", "stripes", "cells")


class MaterialStyle(NamedTuple):
    """Ranges an appearance of one material kind draws from (low, high)."""

    noise_weight: tuple[float, float]  # weight of fBm in the palette coordinate
    octaves: int  # fBm octaves
    speckle: tuple[float, float]  # amplitude of fine brightness speckle
    dirt: tuple[float, float]  # darkening by occlusion (0: none, 1: black when fully enclosed)
    edge_wear: tuple[float, float]  # lightening of convex edges towards the lightest colour
    pattern: str | None  # pattern the kind always has, or None to draw one


MATERIAL_STYLES = {
    "matte": MaterialStyle((0.2, 0.6), 3, (0.0, 0.05), (0.1, 0.4), (0.0, 0.2), None),
    "stone": MaterialStyle((0.6, 1.2), 6, (0.1, 0.3), (0.3, 0.6), (0.0, 0.3), None),
    "glazed": MaterialStyle((0.1, 0.4), 3, (0.0, 0.03), (0.2, 0.5), (0.0, 0.1), None),
    "organic": MaterialStyle((0.3, 0.8), 4, (0.05, 0.15), (0.2, 0.5), (0.1, 0.4), "cells"),
    "metal": MaterialStyle((0.2, 0.6), 5, (0.05, 0.2), (0.3, 0.7), (0.3, 0.7), None),
    "wood": MaterialStyle((0.3, 0.7), 4, (0.02, 0.1), (0.1, 0.4), (0.0, 0.2), "stripes"),
}
MATERIAL_KINDS = tuple(MATERIAL_STYLES)

_FBM_STD = 0.15  # typical standard deviation of 3-6 octave fBm; divides it to about unit spread
_SPHERE = 2048  # directions on which lighting is normalised


@dataclass(frozen=True)
class Appearance:
    """Parameters of one procedural albedo; draw with `draw_appearance` or `appearance_from_prompt`.

    palette          : (k, 3) float32 linear RGB, k in 2..4, sorted dark to light; the darkest is
                       at most half as bright as the lightest
    material         : one of MATERIAL_KINDS
    noise            : the noise tables
    noise_scale      : fBm cells per working-frame unit (unit cube)
    noise_weight     : weight of fBm (about unit spread) in the palette coordinate
    octaves          : fBm octaves
    geometry_weights : (5,) float32 weights of the centred features (FEATURE_NAMES order, each
                       mapped to [-1, 1]) in the palette coordinate
    bias, contrast   : palette coordinate t = sigmoid(contrast * (geometry + noise + bias))
    speckle          : amplitude of fine multiplicative brightness noise
    dirt             : darkening factor 1 - dirt * occlusion
    edge_wear        : blend of convex edges towards the lightest palette colour
    weathering       : blend of faces turned to `weather_direction` towards the lightest colour
    weather_direction: (3,) unit vector, working frame
    pattern          : one of PATTERNS
    pattern_colour   : (3,) float32 linear RGB of the pattern
    pattern_scale    : pattern cells (spots, scales) or stripe periods per working-frame unit
    pattern_axis     : (3,) unit vector across stripes
    """

    palette: np.ndarray
    material: str
    noise: NoiseField
    noise_scale: float
    noise_weight: float
    octaves: int
    geometry_weights: np.ndarray
    bias: float
    contrast: float
    speckle: float
    dirt: float
    edge_wear: float
    weathering: float
    weather_direction: np.ndarray
    pattern: str
    pattern_colour: np.ndarray
    pattern_scale: float
    pattern_axis: np.ndarray

    def as_dict(self) -> dict:
        """JSON-ready parameters for the record (the noise tables are left out: they follow from
        the seed the appearance was drawn with)."""
        return {
            "palette": self.palette.tolist(),
            "material": self.material,
            "noise_scale": self.noise_scale,
            "noise_weight": self.noise_weight,
            "octaves": self.octaves,
            "geometry_weights": dict(
                zip(FEATURE_NAMES, self.geometry_weights.tolist(), strict=True)
            ),
            "bias": self.bias,
            "contrast": self.contrast,
            "speckle": self.speckle,
            "dirt": self.dirt,
            "edge_wear": self.edge_wear,
            "weathering": self.weathering,
            "weather_direction": self.weather_direction.tolist(),
            "pattern": self.pattern,
            "pattern_colour": self.pattern_colour.tolist(),
            "pattern_scale": self.pattern_scale,
            "pattern_axis": self.pattern_axis.tolist(),
        }


@dataclass(frozen=True)
class Lighting:
    """Lighting of one view, working frame; draw with `draw_lighting`.

    ambient    : (3,) float32 constant irradiance, linear RGB
    directions : (L, 3) float32 unit vectors towards each directional light
    colours    : (L, 3) float32 irradiance of each light on a surface facing it, linear RGB
    sh         : (9, 3) float32 irradiance of the environment in the basis of
                 stages.delighting.sh.sh_basis, per channel
    specular   : Blinn-Phong strength (0: no specular)
    shininess  : Blinn-Phong exponent
    """

    ambient: np.ndarray
    directions: np.ndarray
    colours: np.ndarray
    sh: np.ndarray
    specular: float
    shininess: float

    def as_dict(self) -> dict:
        """JSON-ready lighting, for the record."""
        return {
            "ambient": self.ambient.tolist(),
            "directions": self.directions.tolist(),
            "colours": self.colours.tolist(),
            "sh": self.sh.tolist(),
            "specular": self.specular,
            "shininess": self.shininess,
        }


def draw_appearance(
    rng: np.random.Generator,
    *,
    colours: np.ndarray | None = None,
    material: str | None = None,
    pattern: str | None = None,
) -> Appearance:
    """Draw an appearance. Every argument left None is drawn.

    rng      : the only source of randomness
    colours  : (k, 3) linear RGB the palette must contain (extra ones beyond 4 are dropped);
               the rest of the palette is drawn around the first
    material : one of MATERIAL_KINDS
    pattern  : one of PATTERNS (the material kind's own pattern wins when it has one)
    """
    if material is not None and material not in MATERIAL_STYLES:
        raise ValueError(f"material must be one of {MATERIAL_KINDS}, got {material!r}")
    if pattern is not None and pattern not in PATTERNS:
        raise ValueError(f"pattern must be one of {PATTERNS}, got {pattern!r}")
    given = np.zeros((0, 3)) if colours is None else np.asarray(colours, dtype=np.float64)
    if given.ndim != 2 or given.shape[1] != 3:
        raise ValueError(f"colours must be (k, 3) linear RGB, got {given.shape}")

    material = material or MATERIAL_KINDS[rng.integers(len(MATERIAL_KINDS))]
    style = MATERIAL_STYLES[material]
    palette = _palette(rng, given[:4])
    pattern = style.pattern or pattern or PATTERNS[rng.integers(len(PATTERNS))]

    # Convexity dominates (bump tops vs creases); cavities mostly lower, orientation and height
    # add gradients.
    sign = rng.choice([-1.0, 1.0])
    weights = np.array(
        [
            sign * rng.uniform(0.8, 2.0),
            sign * rng.uniform(0.0, 1.0),
            -rng.uniform(0.0, 1.0),
            rng.uniform(-0.6, 0.6),
            rng.uniform(-0.6, 0.6),
        ]
    )
    axis = _unit(rng.standard_normal(3))
    weather = _unit(rng.standard_normal(3) * 0.5 + np.array([0.0, 1.0, 0.0]))
    return Appearance(
        palette=palette.astype(np.float32),
        material=material,
        noise=noise_field(rng),
        noise_scale=float(rng.uniform(2.0, 10.0)),
        noise_weight=float(rng.uniform(*style.noise_weight)),
        octaves=style.octaves,
        geometry_weights=weights.astype(np.float32),
        bias=float(rng.uniform(-0.3, 0.3)),
        contrast=float(rng.uniform(1.5, 3.0)),
        speckle=float(rng.uniform(*style.speckle)),
        dirt=float(rng.uniform(*style.dirt)),
        edge_wear=float(rng.uniform(*style.edge_wear)),
        weathering=float(rng.uniform(0.0, 0.3)),
        weather_direction=weather.astype(np.float32),
        pattern=pattern,
        pattern_colour=srgb_to_linear(
            _hsv_to_rgb(rng.random(), rng.uniform(0.2, 0.8), rng.uniform(0.1, 0.9))
        ).astype(np.float32),
        pattern_scale=float(rng.uniform(4.0, 16.0)),
        pattern_axis=axis.astype(np.float32),
    )


def appearance_from_prompt(prompt: str, base_seed: int) -> Appearance:
    """The appearance of one prompt: drawn from `appearance_seed(prompt, base_seed)`, with the
    palette, material kind and pattern the prompt names (stages.views.prompts.prompt_hints)."""
    hints = prompt_hints(prompt)
    return draw_appearance(
        np.random.default_rng(appearance_seed(prompt, base_seed)),
        colours=hints.colours,
        material=hints.material,
        pattern=hints.pattern,
    )


def albedo_at(
    appearance: Appearance, points: np.ndarray, normals: np.ndarray, features: np.ndarray
) -> np.ndarray:
    """Albedo of the appearance at surface points.

    points   : (N, 3) float, working frame (unit cube)
    normals  : (N, 3) float unit surface normals, working frame
    features : (N, 5) float, FEATURE_NAMES order (SurfaceFeatures.as_matrix, interpolated to the
               points)
    returns (N, 3) float32 linear RGB in [0, 1]
    """
    p = np.asarray(points, dtype=np.float64)
    n = np.asarray(normals, dtype=np.float64)
    f = np.asarray(features, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {p.shape}")
    if n.shape != p.shape:
        raise ValueError(f"normals must be (N, 3) = {p.shape}, got {n.shape}")
    if f.shape != (len(p), len(FEATURE_NAMES)):
        raise ValueError(
            f"features must be (N, {len(FEATURE_NAMES)}) = {(len(p), len(FEATURE_NAMES))} in "
            f"order {FEATURE_NAMES}, got {f.shape}: pass SurfaceFeatures.as_matrix()"
        )
    a = appearance
    convexity, occlusion = f[:, 0], f[:, 2]

    # 1. Palette coordinate from geometry and noise, through a sigmoid.
    centred = centre(f)
    mottling = fbm(a.noise, p * a.noise_scale, octaves=a.octaves) / _FBM_STD
    logit = centred @ a.geometry_weights + a.noise_weight * mottling + a.bias
    colour = _ramp(a.palette.astype(np.float64), 1.0 / (1.0 + np.exp(-a.contrast * logit)))

    # 2. Pattern on top.
    lightest = a.palette[-1].astype(np.float64)
    if a.pattern == "spots":
        f1 = cellular_noise(a.noise, p * a.pattern_scale)[:, 0]
        colour = _mix(colour, a.pattern_colour, _smoothstep(0.35, 0.25, f1))
    elif a.pattern == "stripes":
        warp = fbm(a.noise, p * a.noise_scale * 0.5, octaves=2) / _FBM_STD
        phase = p @ a.pattern_axis * a.pattern_scale + 0.3 * warp
        colour = _mix(colour, a.pattern_colour, _smoothstep(0.2, 0.6, np.sin(2 * np.pi * phase)))
    elif a.pattern == "cells":
        cells = cellular_noise(a.noise, p * a.pattern_scale)
        border = _smoothstep(0.15, 0.0, cells[:, 1] - cells[:, 0])
        colour = _mix(colour, a.palette[0].astype(np.float64) * 0.6, border)

    # 3. Wear: lighter convex edges and weathered faces, speckle, dirt in cavities.
    colour = _mix(colour, lightest, a.edge_wear * np.clip(convexity, 0.0, 1.0) ** 2)
    facing = np.clip(n @ a.weather_direction, 0.0, 1.0)
    colour = _mix(colour, lightest, a.weathering * facing**2)
    speckle = gradient_noise(a.noise, p * a.noise_scale * 16.0 + a.noise.shifts[-1])
    colour = colour * (1.0 + a.speckle * speckle)[:, None]
    colour = colour * (1.0 - a.dirt * occlusion)[:, None]
    return np.clip(colour, 0.0, 1.0).astype(np.float32)


def draw_lighting(
    rng: np.random.Generator, toward: np.ndarray | None = None, specular_probability: float = 0.5
) -> Lighting:
    """Draw a lighting: a key light, 0-2 fill lights, an ambient term, a sky-to-ground SH
    environment and, with `specular_probability`, a specular term.

    toward : optional (3,) direction from the object to the camera (working frame); the key
             light is then drawn within 60 degrees of it, like a studio key light, so the
             brightest side faces the camera; without it, the key comes from the upper half.
    Normalisation (`normalise_lighting`): the diffuse irradiance is scaled per channel so its
    maximum over all directions is 1 (a surface facing the brightest light shows its albedo; only
    specular exceeds it). stages.delighting.sh uses the same convention to fix the albedo scale.
    """
    n_fill = int(rng.integers(0, 3))
    if toward is None:
        key = _unit(rng.standard_normal(3) * np.array([1.0, 0.5, 1.0]) + np.array([0.0, 1.0, 0.0]))
    else:
        key = _cone(rng, _unit(np.asarray(toward, dtype=np.float64).reshape(3)), np.radians(60))
    directions = np.vstack([key[None], _unit(rng.standard_normal((n_fill, 3)))])
    tint = rng.uniform(-0.15, 0.15, (1 + n_fill, 3))
    colours = (1.0 + tint) * np.concatenate([[1.0], rng.uniform(0.1, 0.6, n_fill)])[:, None]
    ambient = rng.uniform(0.05, 0.25) * (1.0 + rng.uniform(-0.05, 0.05, 3))
    sky = rng.uniform(0.1, 0.5) * (1.0 + rng.uniform(-0.1, 0.1, 3))
    sh = np.zeros((9, 3))
    sh[0] = sky / 0.282095  # DC
    sh[1] = sky * rng.uniform(0.0, 0.8) / 0.488603  # brighter above (Y1-1 is y)
    sh[4:] = sky * rng.uniform(-0.1, 0.1, (5, 1)) / 0.5  # mild quadratic variation

    specular = float(rng.uniform(0.05, 0.4)) if rng.random() < specular_probability else 0.0
    return normalise_lighting(
        Lighting(
            ambient=ambient.astype(np.float32),
            directions=directions.astype(np.float32),
            colours=colours.astype(np.float32),
            sh=sh.astype(np.float32),
            specular=specular,
            shininess=float(rng.uniform(8.0, 64.0)),
        )
    )


def normalise_lighting(lighting: Lighting) -> Lighting:
    """Scale a lighting per channel so its brightest diffuse irradiance over all directions is 1
    (checked on 2048 near-uniform directions); specular strength is kept, it scales with the
    light colours."""
    peak = diffuse_irradiance(_fibonacci_sphere(_SPHERE), lighting).max(axis=0)
    if np.any(peak <= 0):
        raise ValueError(f"lighting has no positive irradiance in some channel (peak {peak})")
    return replace(
        lighting,
        ambient=(lighting.ambient / peak).astype(np.float32),
        colours=(lighting.colours / peak).astype(np.float32),
        sh=(lighting.sh / peak).astype(np.float32),
    )


def diffuse_irradiance(normals: np.ndarray, lighting: Lighting) -> np.ndarray:
    """Diffuse irradiance: ambient + clamped-cosine directional lights + SH environment,
    clamped at 0.

    normals : (..., 3) float unit normals, working frame
    returns (..., 3) float64 linear RGB
    """
    n = np.asarray(normals, dtype=np.float64)
    if n.shape[-1:] != (3,):
        raise ValueError(f"normals must be (..., 3), got {n.shape}")
    cosine = np.maximum(n @ np.asarray(lighting.directions, dtype=np.float64).T, 0.0)
    e = lighting.ambient + cosine @ np.asarray(lighting.colours, dtype=np.float64)
    e = e + sh_basis(n) @ np.asarray(lighting.sh, dtype=np.float64)
    return np.maximum(e, 0.0)


def shade(
    albedo: np.ndarray,
    normals_world: np.ndarray,
    view_dirs: np.ndarray,
    mask: np.ndarray,
    lighting: Lighting,
    background: np.ndarray,
) -> np.ndarray:
    """Render a lit view: albedo x diffuse irradiance + Blinn-Phong specular, over a background.

    albedo        : (H, W, 3) float linear RGB in [0, 1]
    normals_world : (H, W, 3) float unit normals, working frame
    view_dirs     : (H, W, 3) float unit vectors from the surface point towards the camera,
                    working frame
    mask          : (H, W) bool, pixels on the object
    lighting      : the view's lighting
    background    : (3,) or (H, W, 3) float linear RGB shown off the mask
    returns (H, W, 3) float32 linear RGB, clipped to [0, 1] like an 8-bit camera (highlights
            saturate; stages.delighting.sh gives clipped pixels zero confidence)
    """
    albedo = np.asarray(albedo, dtype=np.float64)
    if albedo.ndim != 3 or albedo.shape[2] != 3:
        raise ValueError(f"albedo must be (H, W, 3) linear RGB, got {albedo.shape}")
    shape = albedo.shape
    n = np.asarray(normals_world, dtype=np.float64)
    v = np.asarray(view_dirs, dtype=np.float64)
    mask = np.asarray(mask, dtype=bool)
    if n.shape != shape or v.shape != shape:
        raise ValueError(
            f"normals_world and view_dirs must be {shape} like albedo, got {n.shape} and {v.shape}"
        )
    if mask.shape != shape[:2]:
        raise ValueError(f"mask must be (H, W) = {shape[:2]}, got {mask.shape}")
    bg = np.broadcast_to(np.asarray(background, dtype=np.float64), shape)

    lit = albedo * diffuse_irradiance(n, lighting)
    if lighting.specular > 0:
        for direction, colour in zip(lighting.directions, lighting.colours, strict=True):
            half = _unit(v + direction)
            facing = (n @ direction) > 0
            highlight = np.maximum(np.einsum("hwc,hwc->hw", n, half), 0.0) ** lighting.shininess
            lit = lit + (lighting.specular * highlight * facing)[..., None] * colour
    return np.where(mask[..., None], np.clip(lit, 0.0, 1.0), bg).astype(np.float32)


def _palette(rng: np.random.Generator, given: np.ndarray) -> np.ndarray:
    """(k, 3) linear palette, k in 2..4, containing `given`, sorted by luminance, darkest at most
    half as bright as the lightest."""
    k = max(int(rng.integers(2, 5)), len(given))
    hue = rng.random() if len(given) == 0 else _hue(given[0])
    scheme = rng.choice([0.0, 0.08, 0.5, 1 / 3])  # monochrome, analogous, complementary, triad
    drawn = []
    for i in range(k - len(given)):
        h = (hue + scheme * (i + 1) * rng.choice([-1, 1]) + rng.normal(0, 0.02)) % 1.0
        drawn.append(_hsv_to_rgb(h, rng.uniform(0.15, 0.85), rng.uniform(0.2, 0.95)))
    palette = np.vstack([given, srgb_to_linear(np.array(drawn).reshape(-1, 3))])
    palette = palette[np.argsort(luminance(palette), kind="stable")]
    dark, light = luminance(palette[0]), luminance(palette[-1])
    if dark > 0.5 * light:
        palette[0] = palette[0] * (0.5 * light / max(dark, 1e-6))
    return np.clip(palette, 0.005, 0.95)


def _ramp(palette: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(N, 3) piecewise-linear interpolation through the palette at t in [0, 1]."""
    x = t * (len(palette) - 1)
    i = np.minimum(np.floor(x).astype(np.int64), len(palette) - 2)
    return _mix(palette[i], palette[i + 1], x - i)


def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    t = np.asarray(t)[:, None]
    return a + (np.asarray(b) - a) * t


def _smoothstep(edge0: float, edge1: float, x: np.ndarray) -> np.ndarray:
    u = np.clip((x - edge0) / (edge1 - edge0), 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def _cone(rng: np.random.Generator, axis: np.ndarray, half_angle: float) -> np.ndarray:
    """A direction drawn uniformly in solid angle within `half_angle` of the unit `axis`."""
    cos_theta = rng.uniform(np.cos(half_angle), 1.0)
    phi = rng.uniform(0.0, 2.0 * np.pi)
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = _unit(np.cross(axis, helper))
    w = np.cross(axis, u)
    sin_theta = np.sqrt(1.0 - cos_theta**2)
    return _unit(cos_theta * axis + sin_theta * (np.cos(phi) * u + np.sin(phi) * w))


def _fibonacci_sphere(n: int) -> np.ndarray:
    """(n, 3) near-uniform unit directions."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(1.0 - z * z)
    phi = np.pi * (1.0 + 5**0.5) * i
    return np.column_stack([r * np.cos(phi), z, r * np.sin(phi)])


def _hue(rgb_linear: np.ndarray) -> float:
    """Hue in [0, 1) of a linear RGB colour."""
    r, g, b = rgb_linear
    mx, mn = max(r, g, b), min(r, g, b)
    if mx - mn < 1e-9:
        return 0.0
    if mx == r:
        h = ((g - b) / (mx - mn)) % 6.0
    elif mx == g:
        h = (b - r) / (mx - mn) + 2.0
    else:
        h = (r - g) / (mx - mn) + 4.0
    return float(h / 6.0)


def _hsv_to_rgb(h: float, s: float, v: float) -> np.ndarray:
    """sRGB-encoded colour of hue, saturation, value, all in [0, 1]."""
    k = (np.array([5.0, 3.0, 1.0]) + h * 6.0) % 6.0
    return v - v * s * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)
