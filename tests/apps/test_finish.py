"""What follows the averaged passes of `complete`: continuation and detail (stages.apps.finish)."""

import numpy as np
import pytest

from stages.apps.detail import transfer_detail
from stages.apps.finish import finish_completion
from stages.baselines.surface import surface_data
from stages.baselines.surface_kriging import regression_kriging
from stages.geometry.raycast import RayCaster
from tests.apps.scenes import bumpy_ball, one_view, true_texture

T = 64


@pytest.fixture(scope="module")
def scene():
    mesh = bumpy_ball()
    caster = RayCaster(mesh)
    view = one_view(mesh, caster, true_texture(T), resolution=96)
    surface = surface_data(mesh, T)
    known = view.alpha > 0
    # a flat completion: the known texels kept, the mean known colour elsewhere
    flat = np.where(known[..., None], view.texture,
                    view.texture[known].mean(axis=0)).astype(np.float32)
    return caster, view.texture.astype(np.float32), known, surface, flat


def test_neither_step_leaves_the_completion_as_it_is(scene):
    caster, partial, known, surface, flat = scene
    done = finish_completion(flat, partial, known, surface, caster, 0, continuation="none",
                             detail="none")
    assert done.texture is flat and done.gains is None and done.covariance is None


def test_the_continuation_adds_the_kriged_residual_to_the_new_texels_only(scene):
    caster, partial, known, surface, flat = scene
    done = finish_completion(flat, partial, known, surface, caster, 7, detail="none")
    _, correction, covariance = regression_kriging(partial, known, surface,
                                                   rng=np.random.default_rng([7, 6]))
    new = surface.mapped & ~known
    assert done.covariance == covariance and covariance.length > 0
    assert np.array_equal(done.texture[~new], flat[~new])
    assert np.array_equal(done.texture[new], np.clip(flat + correction, 0, 1)[new])
    assert np.abs(correction[new]).max() > 0.01  # it does add something beside the edge


def test_the_detail_comes_after_the_continuation_from_the_chosen_donor(scene):
    caster, partial, known, surface, flat = scene
    continued = finish_completion(flat, partial, known, surface, caster, 7,
                                  detail="none").texture
    regression, _, _ = regression_kriging(partial, known, surface,
                                          rng=np.random.default_rng([7, 6]))
    want, gains = transfer_detail(continued, regression, partial, known, surface.mapped,
                                  scales=(1.0, 2.0), strength=0.5)
    done = finish_completion(flat, partial, known, surface, caster, 7, scales=(1.0, 2.0))
    assert np.array_equal(done.texture, want) and done.gains == gains and len(gains) == 2
    copy = finish_completion(flat, partial, known, surface, caster, 7, detail="geometry_nn",
                             scales=(1.0, 2.0))
    assert not np.array_equal(copy.texture, done.texture)
    assert np.array_equal(copy.texture[known], flat[known])


def test_unknown_steps_are_named(scene):
    caster, partial, known, surface, flat = scene
    with pytest.raises(ValueError, match="unknown continuation 'spline'"):
        finish_completion(flat, partial, known, surface, caster, 0, continuation="spline")
    with pytest.raises(ValueError, match="unknown detail 'sharpen'"):
        finish_completion(flat, partial, known, surface, caster, 0, detail="sharpen")
