"""Completion baselines (stages.baselines): every method keeps the contract (known texels come
back bit for bit, every texel is filled from known texels only, bad inputs say what to do), the
UV-space inpaintings continue a smooth texture, mean_colour is the exact mean, and geometry_nn
and surface_knn recover a texture that follows the geometry far better than the mean or the
nearest texel; surface_knn's held-out prior never lets a known texel see its own block;
surface_kriging's covariance fit and kriging recover a sampled field and carry the texture on
across the edge of the known region."""

from __future__ import annotations

import typing
from typing import NamedTuple

import numpy as np
import pytest
from scipy.spatial import cKDTree

from stages import evaluate
from stages.apps.shrink import held_out_weight, predictability, shrink_toward_mean
from stages.baselines.geometry_nn import _rotations, geometry_nn_fill
from stages.baselines.mean_colour import mean_colour_fill
from stages.baselines.registry import BASELINES
from stages.baselines.surface import SurfaceData, surface_data
from stages.baselines.surface_knn import (
    held_out_prior,
    surface_knn_fill,
    surface_knn_fit,
    texel_features,
)
from stages.baselines.surface_kriging import (
    NUGGET_FLOOR,
    REACH,
    Covariance,
    fit_covariance,
    krige,
    regression_kriging,
    surface_kriging_fill,
)
from stages.baselines.uv_inpaint import fsr_fill, nearest_fill, nearest_known
from stages.geometry.cameras import Camera
from stages.geometry.mesh import Mesh
from stages.geometry.patches import render_patches
from stages.geometry.raycast import RayCaster
from stages.geometry.sampling import sample_local_cameras
from stages.geometry.shapes import bumpy_sphere
from stages.geometry.texture import render_material, texels_read
from stages.geometry.uvraster import UVRaster, interpolate
from stages.views.features import surface_features

UV_SPACE = ("telea", "fsr", "nearest")


def _options(name: str, seed: int = 0) -> dict:
    """Options a contract test passes: geometry_nn (fewer cameras, for speed), surface_knn and
    surface_kriging need a generator."""
    if name == "geometry_nn":
        return {"rng": np.random.default_rng(seed), "sources": 64, "density": 2.0}
    if name in ("surface_knn", "surface_kriging"):
        return {"rng": np.random.default_rng(seed)}
    return {}


# -- scenes ----------------------------------------------------------------------------------


def _disc_surface(mapped: np.ndarray) -> SurfaceData:
    """A surface whose raster maps exactly `mapped` (UV-space methods read only the mask)."""
    mesh = Mesh(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]]), np.array([[0, 1, 2]]),
                np.array([[0, 0], [1, 0], [0, 1.0]]))
    t = mapped.shape[0]
    raster = UVRaster(np.where(mapped, 0, -1).astype(np.int32), np.zeros((t, t, 3), np.float32),
                      mapped, mesh.faces)
    return SurfaceData(mesh, raster)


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
    return truth, partial, known, _disc_surface(mapped)


class GeometryScene(NamedTuple):
    surface: SurfaceData
    truth: np.ndarray  # (T, T, 3) float32 colour by convexity
    partial: np.ndarray  # (T, T, 3) float32, NaN where unknown
    known: np.ndarray  # (T, T) bool, the mapped texels of the side x > -0.05
    unseen: np.ndarray  # (T, T) bool, mapped and not known


def _convexity(mesh: Mesh) -> np.ndarray:
    """(V,) float64 umbrella-operator convexity -(mean of neighbours - vertex) . normal, welded
    across UV seams (positive on bump tops, negative in the folds around them)."""
    _, weld = np.unique(mesh.vertices, axis=0, return_inverse=True)
    weld = weld.reshape(-1)
    n = int(weld.max()) + 1
    faces = weld[mesh.faces]
    position = np.zeros((n, 3))
    position[weld] = mesh.vertices
    normal = np.zeros((n, 3))
    normal[weld] = mesh.vertex_normals
    total, count = np.zeros((n, 3)), np.zeros(n)
    for a, b in ((0, 1), (1, 2), (2, 0), (1, 0), (2, 1), (0, 2)):
        np.add.at(total, faces[:, a], position[faces[:, b]])
        np.add.at(count, faces[:, a], 1.0)
    return -((total / count[:, None] - position) * normal).sum(axis=1)[weld]


@pytest.fixture(scope="module")
def bumps() -> GeometryScene:
    """A bumpy ball (30 bumps, 1728 faces) coloured by convexity, red on the bumps and blue on
    the rest, at 96^2; the side x > -0.05 known (54% of the mapped texels)."""
    shape = bumpy_sphere(np.random.default_rng(3), 12, bumps=30, height=0.15)
    lo, hi = shape.vertices.min(axis=0), shape.vertices.max(axis=0)
    mesh = Mesh((shape.vertices - (lo + hi) / 2) / (hi - lo).max(), shape.faces, shape.uv)
    surface = surface_data(mesh, 96)
    k = _convexity(mesh)
    k = (k - np.median(k)) / k.std()
    red = 1.0 / (1.0 + np.exp(-3.0 * (k - 0.5)))
    colour = np.array([0.1, 0.2, 0.7]) + red[:, None] * np.array([0.7, -0.05, -0.6])
    truth = interpolate(surface.raster, colour)
    x = interpolate(surface.raster, mesh.vertices)[..., 0]
    known = surface.mapped & (x > -0.05)
    partial = np.where(known[..., None], truth, np.nan).astype(np.float32)
    return GeometryScene(surface, truth, partial, known, surface.mapped & ~known)


def _psnr(a: np.ndarray, b: np.ndarray, where: np.ndarray) -> float:
    return float(10 * np.log10(1.0 / np.mean((a[where] - b[where]) ** 2)))


# -- the registry ----------------------------------------------------------------------------


def test_registry_lists_all_seven_and_evaluate_computes_them_by_default():
    names = tuple(BASELINES)
    assert names == ("telea", "fsr", "nearest", "mean_colour", "geometry_nn", "surface_knn",
                     "surface_kriging")
    assert names == evaluate.BASELINES
    assert typing.get_args(evaluate.BaselineName) == names
    assert evaluate.EvaluateParams().baselines == names


# -- the contract, every method --------------------------------------------------------------


@pytest.mark.parametrize("name", list(BASELINES))
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_known_texels_unchanged_and_every_texel_filled(name, dtype, bumps):
    partial = bumps.partial.astype(dtype)
    completed = BASELINES[name](partial, bumps.known, bumps.surface, **_options(name))
    assert completed.shape == partial.shape and completed.dtype == dtype
    assert np.array_equal(completed[bumps.known], partial[bumps.known])  # bit-identical
    assert np.isfinite(completed).all()  # unmapped padding included
    assert completed[bumps.unseen].min() >= 0.0 and completed[bumps.unseen].max() <= 1.0


@pytest.mark.parametrize("name", list(BASELINES))
def test_values_at_unknown_texels_never_leak_in(name, bumps):
    garbage = np.where(bumps.known[..., None], bumps.partial, 1e3).astype(np.float32)
    np.testing.assert_array_equal(
        BASELINES[name](garbage, bumps.known, bumps.surface, **_options(name)),
        BASELINES[name](bumps.partial, bumps.known, bumps.surface, **_options(name)),
    )


@pytest.mark.parametrize("name", list(BASELINES))
def test_bad_inputs_raise_with_guidance(name, bumps):
    fill, options = BASELINES[name], _options(name)
    partial, known, surface = bumps.partial, bumps.known, bumps.surface
    with pytest.raises(ValueError, match="known has no texel"):
        fill(partial, np.zeros_like(known), surface, **options)
    with pytest.raises(ValueError, match=r"known must be \(T, T\) = \(96, 96\) bool"):
        fill(partial, known.astype(np.uint8), surface, **options)
    with pytest.raises(ValueError, match="decode 8-bit textures to float first"):
        fill((np.nan_to_num(partial) * 255).astype(np.uint8), known, surface, **options)
    with pytest.raises(ValueError, match=r"texture must be \(T, T, 3\) RGB, got \(96, 96\)"):
        fill(partial[..., 0], known, surface, **options)
    with pytest.raises(ValueError, match=r"surface.raster is \(48, 48\).*surface_data\(mesh, 96\)"):
        fill(partial, known, surface_data(surface.mesh, 48), **options)
    with pytest.raises(ValueError, match="surface must be SurfaceData"):
        fill(partial, known, surface.mapped, **options)


# -- UV-space inpainting ---------------------------------------------------------------------


@pytest.mark.parametrize("name", UV_SPACE)
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_uv_inpainting_continues_a_smooth_texture(name, dtype):
    truth, partial, known, surface = _partial_texture(dtype=dtype)
    completed = BASELINES[name](partial, known, surface)
    assert completed.dtype == dtype and np.array_equal(completed[known], partial[known])
    unseen = surface.mapped & ~known
    assert completed[unseen].min() >= 0.0 and completed[unseen].max() <= 1.0
    # The fill continues a smooth texture: far better than the mid-grey guess.
    error = np.abs(completed[unseen] - truth[unseen]).mean()
    assert error < 0.12
    assert error < 0.7 * np.abs(0.5 - truth[unseen]).mean()


def test_nearest_fill_copies_the_closest_known_texel():
    texture = np.zeros((5, 5, 3), np.float32)
    known = np.zeros((5, 5), bool)
    known[0, 0], known[4, 4] = True, True
    texture[0, 0], texture[4, 4] = (1.0, 0.0, 0.0), (0.0, 0.0, 1.0)
    completed = nearest_fill(texture, known, _disc_surface(np.ones((5, 5), bool)))
    assert completed[1, 1].tolist() == [1.0, 0.0, 0.0]
    assert completed[3, 4].tolist() == [0.0, 0.0, 1.0]


def test_nearest_known_works_on_any_channels_and_needs_a_known_texel():
    values = np.arange(4 * 4 * 2, dtype=np.float32).reshape(4, 4, 2)
    known = np.zeros((4, 4), bool)
    known[3, 3] = True
    assert (nearest_known(values, known) == values[3, 3]).all()
    with pytest.raises(ValueError, match=r"known must be a \(T, T\) = \(4, 4\) mask"):
        nearest_known(values, np.zeros((4, 4), bool))


def test_fsr_above_max_size_runs_downsampled_and_keeps_known_texels():
    truth, partial, known, surface = _partial_texture(size=128)
    completed = fsr_fill(partial, known, surface, max_size=64)
    assert np.array_equal(completed[known], partial[known])
    unseen = surface.mapped & ~known
    assert np.abs(completed[unseen] - truth[unseen]).mean() < 0.15


# -- mean colour -----------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_mean_colour_is_the_exact_mean_of_the_mapped_known_texels(dtype):
    rng = np.random.default_rng(1)
    texture = rng.random((16, 16, 3)).astype(dtype)
    mapped = np.zeros((16, 16), bool)
    mapped[2:14, 2:14] = True
    known = mapped & (rng.random((16, 16)) < 0.3)
    known[0, 0] = True  # known padding outside the mapped texels does not count
    texture[0, 0] = 1e3
    completed = mean_colour_fill(texture, known, _disc_surface(mapped))
    mean = texture[known & mapped].mean(axis=0, dtype=np.float64).astype(dtype)
    assert completed.dtype == dtype
    assert np.array_equal(completed[known], texture[known])
    assert (completed[~known] == mean).all()  # mapped and unmapped unknown texels alike


# -- geometry_nn -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def geometry_nn(bumps) -> np.ndarray:
    return geometry_nn_fill(bumps.partial, bumps.known, bumps.surface,
                            rng=np.random.default_rng(0))


@pytest.fixture(scope="module")
def psnr(bumps) -> dict[str, float]:
    """PSNR over the unseen texels of the mean-colour and nearest-texel fills of `bumps`."""
    return {name: _psnr(fill(bumps.partial, bumps.known, bumps.surface), bumps.truth,
                        bumps.unseen) for name, fill in (("mean", mean_colour_fill),
                                                         ("nearest", nearest_fill))}


def test_geometry_nn_recovers_a_geometric_texture_far_better_than_mean_and_nearest(
        bumps, geometry_nn, psnr):
    # Measured at 96^2: geometry_nn 22.0-22.7 dB over 5 seeds, mean colour 15.9, nearest 13.7.
    ours = _psnr(geometry_nn, bumps.truth, bumps.unseen)
    assert ours > psnr["mean"] + 4.0 and ours > psnr["nearest"] + 6.0, (ours, psnr)
    # the bumps themselves come back: unseen texels that are red in the truth are mostly red
    red = bumps.unseen & (bumps.truth[..., 0] > 0.6)
    assert (geometry_nn[red][:, 0] > geometry_nn[red][:, 2]).mean() > 0.75
    assert np.array_equal(geometry_nn[bumps.known], bumps.partial[bumps.known])


def test_geometry_nn_is_deterministic_for_a_fixed_rng(bumps, geometry_nn):
    again = geometry_nn_fill(bumps.partial, bumps.known, bumps.surface,
                             rng=np.random.default_rng(0))
    np.testing.assert_array_equal(again, geometry_nn)


def test_a_turned_source_is_what_a_camera_turned_the_same_way_sees(bumps):
    """A quarter turn of a patch (image and camera-frame normals) equals the render of the same
    camera with its up vector turned to its old right: the rotations geometry_nn matches under
    are rotations of the camera, not mirror images."""
    mesh = bumps.surface.mesh
    caster = RayCaster(mesh)
    a = Camera((0.1, 0.2, 0.9), (0.05, 0.1, 0.4), (0.3, 1.0, 0.1), 0.6, 32, 32)
    b = Camera(a.position, a.look_at, tuple(a.rotation[0]), 0.6, 32, 32)
    turned = _rotations(render_patches(mesh, caster, [a], bumps.truth))
    seen = render_patches(mesh, caster, [b], bumps.truth)
    np.testing.assert_allclose(turned.normals[1], seen.normals[0], atol=1e-6)
    np.testing.assert_array_equal(turned.coverage[1], seen.coverage[0])
    np.testing.assert_allclose(turned.albedo[1], seen.albedo[0], atol=1e-6)
    np.testing.assert_array_equal(turned.albedo[0], render_patches(mesh, caster, [a],
                                                                   bumps.truth).albedo[0])


def test_geometry_nn_rejects_bad_options(bumps):
    with pytest.raises(ValueError, match="need sources >= 1"):
        geometry_nn_fill(bumps.partial, bumps.known, bumps.surface,
                         rng=np.random.default_rng(0), sources=0)
    with pytest.raises(TypeError, match="rng"):
        geometry_nn_fill(bumps.partial, bumps.known, bumps.surface)


# -- surface_knn -----------------------------------------------------------------------------


def test_surface_knn_recovers_a_texture_that_follows_curvature(bumps, psnr):
    # Measured at 96^2: surface_knn 31.0 dB (geometry_nn 22-23), mean colour 15.9, nearest 13.7:
    # the colour is a function of convexity, which the features measure texel by texel.
    completed = surface_knn_fill(bumps.partial, bumps.known, bumps.surface,
                                 rng=np.random.default_rng(0))
    ours = _psnr(completed, bumps.truth, bumps.unseen)
    assert ours > psnr["mean"] + 10.0 and ours > psnr["nearest"] + 12.0, (ours, psnr)
    red = bumps.unseen & (bumps.truth[..., 0] > 0.6)
    assert (completed[red][:, 0] > completed[red][:, 2]).mean() > 0.75


def test_surface_knn_is_deterministic_and_k_counts_known_texels(bumps):
    def fill(k, seed=0):
        return surface_knn_fill(bumps.partial, bumps.known, bumps.surface,
                                rng=np.random.default_rng(seed), k=k)

    np.testing.assert_array_equal(fill(128), fill(128))
    # k = every known texel: each unseen texel is the mean of them all (the mean colour fill)
    everything = fill(int(bumps.known.sum()) + 10)
    mean = bumps.partial[bumps.known].mean(axis=0, dtype=np.float64)
    np.testing.assert_allclose(everything[bumps.unseen], np.broadcast_to(
        mean, everything[bumps.unseen].shape), atol=1e-5)
    # k = 1: every unseen texel copies one known texel's colour exactly
    one = fill(1)
    known_colours = {tuple(c) for c in bumps.partial[bumps.known].tolist()}
    assert all(tuple(c) in known_colours for c in one[bumps.unseen].tolist())
    with pytest.raises(ValueError, match="surface_knn needs k >= 1"):
        fill(0)


def test_held_out_prior_predicts_each_block_without_its_own_colours(bumps, psnr):
    features = texel_features(bumps.surface,
                              surface_features(bumps.surface.mesh, np.random.default_rng(0)))

    def prior(partial, block=0.25):
        return held_out_prior(partial, bumps.known, bumps.surface, features,
                              rng=np.random.default_rng(1), block=block)

    base = prior(bumps.partial)
    assert base.shape == bumps.partial.shape and base.dtype == np.float32
    assert np.isfinite(base).all() and base.min() >= 0.0 and base.max() <= 1.0
    # Unseen texels: the plain surface_knn fill (same features, every known texel).
    plain = surface_knn_fill(bumps.partial, bumps.known, bumps.surface,
                             rng=np.random.default_rng(0))
    np.testing.assert_allclose(base[bumps.unseen], plain[bumps.unseen], atol=1e-6)
    # Known texels come from other blocks, yet the curvature law still recovers them.
    held = _psnr(base, bumps.truth, bumps.known)
    assert held > psnr["mean"] + 8.0, (held, psnr)
    assert not np.allclose(base[bumps.known], bumps.partial[bumps.known], atol=1e-3)
    # Repainting one block's known texels changes every block's prediction but its own.
    positions = interpolate(bumps.surface.raster, bumps.surface.mesh.vertices)
    cells = np.floor(positions / 0.25).astype(int)
    rows, cols = np.nonzero(bumps.known)
    cell = cells[rows[0], cols[0]]
    inside = bumps.known & (cells == cell).all(axis=-1)
    assert 0 < inside.sum() < bumps.known.sum() // 4
    repainted = bumps.partial.copy()
    repainted[inside] = [1.0, 0.0, 1.0]
    moved = prior(repainted)
    np.testing.assert_array_equal(moved[inside], base[inside])
    assert not np.allclose(moved[bumps.known & ~inside], base[bumps.known & ~inside])
    with pytest.raises(ValueError, match="block > 0 and folds >= 2"):
        prior(bumps.partial, block=0.0)
    for where in (np.ones((8, 8), bool), bumps.known.astype(np.uint8)):
        with pytest.raises(ValueError, match=r"where must be a \(T, T\) = \(96, 96\) bool"):
            held_out_prior(bumps.partial, bumps.known, bumps.surface, features,
                           rng=np.random.default_rng(1), where=where)


def test_a_held_out_prior_made_only_where_patches_read_renders_the_same(bumps):
    """build_patches predicts the prior only at the texels its patches' lookups read: their
    renders equal those of the prior made everywhere, to the bit."""
    mesh = bumps.surface.mesh
    features = texel_features(bumps.surface,
                              surface_features(bumps.surface.mesh, np.random.default_rng(0)))
    weights = np.ones(len(mesh.faces)) / len(mesh.faces)
    cameras = sample_local_cameras(mesh, weights, 6, np.random.default_rng(2), (0.15, 0.35),
                                   (0.4, 0.8), 16).cameras
    patches = render_patches(mesh, RayCaster(mesh), cameras, bumps.partial)
    read = texels_read(patches.gbuffers, 96)
    assert 0 < read.sum() < 0.5 * read.size

    def prior(where):
        return held_out_prior(bumps.partial, bumps.known, bumps.surface, features,
                              rng=np.random.default_rng(1), where=where)

    full, part = prior(None), prior(read)
    assert (part[~read] == 0).any() and not (full[~read] == 0).all()
    for g in patches.gbuffers:
        np.testing.assert_array_equal(render_material(g, part).albedo,
                                      render_material(g, full).albedo)


def test_predictability_is_near_one_where_colour_follows_the_surface_and_low_where_not(bumps):
    features = texel_features(bumps.surface,
                              surface_features(bumps.surface.mesh, np.random.default_rng(0)))

    def weight(partial):
        return predictability(partial, bumps.known, bumps.surface, features,
                              rng=np.random.default_rng(1))

    assert weight(bumps.partial) > 0.85  # the colour is a function of convexity
    # Stripes in height: the curvature and occlusion of a texel say nothing of its colour.
    y = interpolate(bumps.surface.raster, bumps.surface.mesh.vertices)[..., 1]
    stripes = np.where(np.sin(40.0 * y)[..., None] > 0, [0.9, 0.8, 0.1], [0.1, 0.3, 0.8])
    striped = np.where(bumps.known[..., None], stripes, np.nan).astype(np.float32)
    assert weight(striped) < 0.3
    flat = np.where(bumps.known[..., None], np.full(3, 0.5), np.nan).astype(np.float32)
    assert weight(flat) == 0.0  # nothing varies: nothing to scale
    with pytest.raises(ValueError, match="knows none"):
        predictability(bumps.partial, np.zeros_like(bumps.known), bumps.surface, features,
                       rng=np.random.default_rng(1))


def test_held_out_weight_hides_one_fold_and_fits_the_completion_of_it(bumps):
    truth, known, surface = bumps.truth.astype(np.float32), bumps.known, bumps.surface
    seen = {}

    def completion(scale):
        def complete(texture, kept):
            seen["kept"] = kept
            assert not texture[known & ~kept].any()  # the hidden texels' colour is not shown
            mean = texture[kept].mean(axis=0, dtype=np.float64)
            return (mean + scale * (truth - mean)).astype(np.float32)
        return complete

    def weight(complete):
        return held_out_weight(truth, known, surface, complete, rng=np.random.default_rng(1))

    w, hidden = weight(completion(2.0))
    assert not (hidden & ~known).any() and np.array_equal(seen["kept"], known & ~hidden)
    assert 0.2 < hidden.sum() / known.sum() < 0.5, hidden.sum() / known.sum()  # 1 of 3 folds
    assert w == pytest.approx(0.5, abs=1e-6)  # twice the deviation: halve it
    assert weight(completion(1.0))[0] == pytest.approx(1.0)  # the truth: keep it
    assert weight(completion(0.0))[0] == 0.0  # the kept mean: nothing to scale
    regression, _ = weight(lambda texture, kept: surface_knn_fill(
        np.where(kept[..., None], texture, np.nan), kept, surface, rng=np.random.default_rng(0)))
    assert regression > 0.85  # the colour follows convexity and the regression sees it
    position = interpolate(surface.raster, surface.mesh.vertices)
    corner = known & (position > 0.0).all(axis=-1)  # in one cube of side 4: one fold
    w, hidden = held_out_weight(truth, corner, surface, completion(2.0),
                                rng=np.random.default_rng(1), block=4.0)
    assert w == 1.0 and not hidden.any()  # nothing to hold out: no shrinkage


def test_shrink_toward_mean_keeps_known_texels_and_scales_the_rest(bumps):
    completed = surface_knn_fill(bumps.partial, bumps.known, bumps.surface,
                                 rng=np.random.default_rng(0))
    mean = bumps.partial[bumps.known].mean(axis=0, dtype=np.float64)
    for w in (0.0, 0.5, 1.0):
        out = shrink_toward_mean(completed, bumps.known, bumps.surface.mapped, w)
        assert out.dtype == completed.dtype
        np.testing.assert_array_equal(out[bumps.known], completed[bumps.known])
        np.testing.assert_allclose(out[bumps.unseen], mean + w * (completed[bumps.unseen] - mean),
                                   atol=1e-6)
    for bad in (-0.1, 1.5):
        with pytest.raises(ValueError, match=r"shrink weight must be in \[0, 1\]"):
            shrink_toward_mean(completed, bumps.known, bumps.surface.mapped, bad)


# -- surface_kriging -------------------------------------------------------------------------


def _exponential_field(points: np.ndarray, length: float, sill: float, nugget: float,
                       rng: np.random.Generator, channels: int = 3) -> np.ndarray:
    """(n, channels) samples of a zero-mean field of covariance sill exp(-d / length) plus
    white noise of variance nugget (Cholesky of the exact covariance)."""
    d = np.linalg.norm(points[:, None] - points[None], axis=-1)
    chol = np.linalg.cholesky(sill * np.exp(-d / length) + 1e-9 * np.eye(len(points)))
    smooth = chol @ rng.standard_normal((len(points), channels))
    return smooth + np.sqrt(nugget) * rng.standard_normal((len(points), channels))


def test_fit_covariance_recovers_the_length_and_the_white_share_of_a_field():
    rng = np.random.default_rng(0)
    points = np.column_stack([rng.random((1500, 2)), np.zeros(1500)])
    values = _exponential_field(points, 0.05, 0.04, 0.006, rng)
    fitted = fit_covariance(points, values, np.random.default_rng(1))
    assert 0.03 < fitted.length < 0.08, fitted
    assert 0.025 < fitted.sill < 0.055 and 0.002 < fitted.nugget < 0.012, fitted
    # pure white noise: no spatial part beyond the floor's share
    white = fit_covariance(points, rng.standard_normal((1500, 3)), np.random.default_rng(1))
    assert white.sill <= (1 - NUGGET_FLOOR) * 1.2 and white.nugget >= NUGGET_FLOOR * 0.8
    assert white.sill < 0.3 * (white.sill + white.nugget), white
    assert fit_covariance(points, np.zeros((1500, 3)), rng).sill == 0.0
    # three texels far apart: no distance has pairs enough to fit a length on
    apart = np.array([[0.0, 0, 0], [1.0, 0, 0], [0, 1.0, 0]])
    assert fit_covariance(apart, np.eye(3), rng) == Covariance(1.0, 0.0, 1.0 / 3.0)
    with pytest.raises(ValueError, match=">= 2 points and one residual row per point"):
        fit_covariance(points[:1], values[:1], rng)


def test_krige_interpolates_the_known_points_and_leaves_far_targets_at_zero():
    rng = np.random.default_rng(2)
    points = rng.random((400, 3)) * [1.0, 1.0, 0.0]
    values = rng.standard_normal((400, 2))
    exact = Covariance(length=0.2, sill=1.0, nugget=1e-8)
    np.testing.assert_allclose(krige(points, values, points[:50], exact), values[:50],
                               atol=1e-4)
    reach = REACH * exact.length
    far = np.array([[0.5, 0.5, reach + 0.01], [0.5, 0.5, 5.0]])
    assert (krige(points, values, far, exact) == 0.0).all()
    # a little beyond the points, the value fades toward the mean (0) with the distance
    near = krige(points, values, np.array([[0.5, 0.5, 0.05], [0.5, 0.5, 0.4]]), exact)
    assert 0.0 < np.abs(near[1]).max() < np.abs(near[0]).max()
    assert (krige(points, values, points[:5], exact._replace(sill=0.0)) == 0.0).all()
    one = krige(points, values, points[:5], exact, k=1)  # one neighbour: its value, scaled
    np.testing.assert_allclose(one, values[:5], atol=1e-6)
    with pytest.raises(ValueError, match="krige needs k >= 1"):
        krige(points, values, points[:5], exact, k=0)


def test_surface_kriging_continues_the_texture_across_the_edge_of_the_known_region(bumps):
    """Colour = the convexity law + a smooth field of position: surface_knn recovers the law and
    restarts from it at the edge; the kriged residual carries the field on beside the edge."""
    positions = interpolate(bumps.surface.raster, bumps.surface.mesh.vertices)
    x, y, z = np.moveaxis(positions, -1, 0)
    field = 0.15 * np.sin(15.0 * x + 1.0)[..., None] * np.stack(
        [np.cos(6.0 * y), np.cos(5.0 * z + 0.5), np.ones_like(y)], axis=-1)
    truth = np.clip(bumps.truth + field, 0.0, 1.0).astype(np.float32)
    partial = np.where(bumps.known[..., None], truth, np.nan).astype(np.float32)
    knn = surface_knn_fill(partial, bumps.known, bumps.surface, rng=np.random.default_rng(0))
    kriged = surface_kriging_fill(partial, bumps.known, bumps.surface,
                                  rng=np.random.default_rng(0))
    gap, _ = cKDTree(positions[bumps.known]).query(positions[bumps.unseen])
    beside = np.zeros_like(bumps.unseen)
    beside[bumps.unseen] = gap < 0.05
    assert 0.05 < beside.sum() / bumps.unseen.sum() < 0.3
    gain = _psnr(kriged, truth, beside) - _psnr(knn, truth, beside)
    assert gain > 1.2, gain  # 1.6 dB here, 3.3 dB within 0.03 of the edge
    assert _psnr(kriged, truth, bumps.unseen) > _psnr(knn, truth, bumps.unseen) + 0.05
    # the fill is the regression plus the correction, which is 0 where nothing is unseen
    fill, correction, fitted = regression_kriging(partial, bumps.known, bumps.surface,
                                                  rng=np.random.default_rng(0))
    assert np.array_equal(fill, kriged)
    assert fitted is not None and fitted.sill > 0
    assert (correction[~bumps.unseen] == 0).all() and np.abs(correction[beside]).mean() > 0.01
    fit = surface_knn_fit(partial, bumps.known, bumps.surface, rng=np.random.default_rng(0))
    np.testing.assert_array_equal(
        fill[bumps.unseen], np.clip(fit + correction, 0.0, 1.0)[bumps.unseen].astype(fill.dtype))
    everything = bumps.surface.mapped | bumps.known
    _, none, nothing = regression_kriging(np.nan_to_num(truth), everything, bumps.surface,
                                          rng=np.random.default_rng(0))
    assert nothing is None and not none.any()
