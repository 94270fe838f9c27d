"""bench/ceiling.py's law rows: the generator's expected colour given the geometry, refused where
the truth is not the generator's bake, and the kriged residual that continues it."""

import numpy as np

from bench.ceiling import law_textures
from stages.geometry.mesh import Mesh
from stages.geometry.shapes import bumpy_sphere
from stages.geometry.uvraster import interpolate, rasterize_uv
from stages.views.features import surface_features
from stages.views.procedural import appearance_from_prompt
from stages.views.render import bake_appearance

PROMPT = "A object in honey amber granite, marked with faint stripes."


def test_law_averages_the_noise_away_and_the_kriged_row_continues_the_known_side():
    shape = bumpy_sphere(np.random.default_rng(3), 10, bumps=20, height=0.15)
    lo, hi = shape.vertices.min(axis=0), shape.vertices.max(axis=0)
    mesh = Mesh((shape.vertices - (lo + hi) / 2) / (hi - lo).max(), shape.faces, shape.uv)
    raster = rasterize_uv(mesh, 64)
    seed = 11
    features = surface_features(mesh, np.random.default_rng(seed)).as_matrix()
    truth = bake_appearance(mesh, raster, features, appearance_from_prompt(PROMPT, seed))
    known = raster.mask & (interpolate(raster, mesh.vertices)[..., 0] > 0.0)
    unseen = raster.mask & ~known

    def rows(truth, draws=8):
        return law_textures(mesh, raster, truth, known, PROMPT, seed, draws,
                            np.random.default_rng(0))

    law, kriged, why = rows(truth)
    assert why is None and law.shape == truth.shape and kriged.shape == truth.shape
    # the mean over noise tables is smoother than the truth and nearer it than a constant
    error = {name: float(((t - truth)[unseen] ** 2).mean())
             for name, t in (("law", law), ("kriged", kriged),
                             ("mean", np.broadcast_to(truth[known].mean(axis=0), truth.shape)))}
    assert error["law"] < error["mean"], error
    assert error["kriged"] < error["law"], error  # the known side says something of its rim
    np.testing.assert_array_equal(kriged[~unseen], law[~unseen])
    # other noise tables estimate the same expectation: two estimates agree far more closely
    # than either agrees with the truth
    again, _, _ = law_textures(mesh, raster, truth, known, PROMPT, seed, 8,
                               np.random.default_rng(1))
    assert np.abs(again - law)[raster.mask].mean() < 0.5 * np.abs(truth - law)[raster.mask].mean()
    # a truth the generator did not make at this seed: no law rows, and why
    other = bake_appearance(mesh, raster, features, appearance_from_prompt(PROMPT, seed + 1))
    assert rows(other)[:2] == (None, None)
    assert "not the procedural generator's at this code" in rows(other)[2]
