"""Cameras and what they cover: visibility matrix, texel projections, extra cameras, greedy
batches."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stages.apps.complete import CompletionSettings, plan_completion
from stages.apps.coverage import (
    CameraSettings,
    camera_set,
    candidate_cameras,
    extra_cameras,
    greedy_batches,
    project_texels,
    unseen_faces,
    visibility_matrix,
)
from stages.geometry.backproject import backproject
from stages.geometry.raycast import render_gbuffer
from tests.apps.conftest import PATCH

SETTINGS = CameraSettings(resolution=PATCH)


def test_candidate_count_follows_area_and_density(ball):
    cams = candidate_cameras(ball.mesh, np.random.default_rng(0), SETTINGS)
    side = 2 * 0.25 * math.tan(0.3)
    assert len(cams) == math.ceil(4.0 * ball.mesh.face_areas.sum() / side**2)
    assert all(c.width == c.height == PATCH for c in cams)
    faces = np.arange(50)
    few = candidate_cameras(ball.mesh, np.random.default_rng(0), SETTINGS, faces)
    assert len(few) == math.ceil(4.0 * ball.mesh.face_areas[faces].sum() / side**2)


def test_visibility_matrix_counts_pixels_per_face_and_camera():
    ids = [np.array([[0, 0, -1], [2, 2, 2]]), np.array([[-1, -1, -1], [1, 0, 1]])]
    m = visibility_matrix(ids, 4)
    assert m.shape == (4, 2)
    assert m.toarray().tolist() == [[2, 1], [0, 2], [3, 0], [0, 0]]
    assert unseen_faces(m, np.array([0, 1, 3])).tolist() == [3]
    with pytest.raises(ValueError, match="face ids reach 7 but the mesh has 4 faces"):
        visibility_matrix([np.array([[7]])], 4)


def test_texel_projections_are_what_backproject_writes(ball):
    cams = candidate_cameras(ball.mesh, np.random.default_rng(1), SETTINGS)[:3]
    t = ball.texels.size
    for camera in cams:
        g = render_gbuffer(ball.mesh, camera, ball.caster)
        proj = project_texels(ball.texels, camera, g)
        image = np.random.default_rng(2).random((PATCH, PATCH, 3)).astype(np.float32)
        full = backproject(ball.texels.surface, camera, g, image)
        assert np.array_equal(proj.texels, np.flatnonzero(full.alpha.reshape(-1) > 0))
        np.testing.assert_array_equal(proj.weight, full.weight.reshape(-1)[proj.texels])
        assert proj.pixels.min() >= 0 and proj.pixels.max() <= PATCH
        assert t * t > proj.texels.max()


def test_extra_cameras_sit_closer_on_the_missed_faces(ball):
    faces = np.array([5, 17, 400])
    cams = extra_cameras(ball.mesh, faces, np.random.default_rng(3), SETTINGS)
    assert len(cams) == 3
    for c in cams:
        distance = np.linalg.norm(np.subtract(c.position, c.look_at))
        assert distance == pytest.approx(0.125)
    s = camera_set(ball.mesh, ball.caster, ball.texels, cams)
    assert s.visibility.shape == (len(ball.mesh.faces), 3)
    seen = np.asarray(s.visibility.sum(axis=1)).reshape(-1) > 0
    assert seen[faces].all()
    assert extra_cameras(ball.mesh, np.zeros(0, int), np.random.default_rng(3), SETTINGS) == []


@pytest.mark.parametrize("scene", ["ball", "spot"])
def test_completion_batches_never_overlap_and_keep_the_overlap_rule(scene, request):
    s = request.getfixturevalue(scene)
    settings = CompletionSettings(cameras=SETTINGS)
    plan = plan_completion(
        s.mesh, s.caster, s.texels, s.view.alpha, np.random.default_rng(0), settings
    )
    assert plan.relaxed == 0 and len(plan.batches) > 3
    done = (s.view.alpha > 0).reshape(-1).copy()
    for batch in plan.batches:
        assert 1 <= len(batch) <= 8
        sets = [plan.cameras.projections[c].texels for c in batch]
        union = np.concatenate(sets)
        assert len(np.unique(union)) == len(union)  # no two targets share a texel
        for texels in sets:
            assert done[texels].mean() >= 0.2  # overlaps completed texture when chosen
        done[union] = True
    mapped = s.texels.mapped.reshape(-1)
    assert done[mapped].mean() > 0.99


def test_greedy_batches_cover_without_disjointness_and_stop_when_nothing_is_new(ball):
    cams = candidate_cameras(ball.mesh, np.random.default_rng(4), SETTINGS, np.arange(100))
    s = camera_set(ball.mesh, ball.caster, ball.texels, cams)
    wanted = np.zeros(ball.texels.size**2, dtype=bool)
    wanted[np.concatenate([p.texels for p in s.projections])] = True
    g = greedy_batches(s.projections, np.zeros_like(wanted), wanted, 4)
    assert g.relaxed == 0 and all(len(b) <= 4 for b in g.batches)
    assert g.done[wanted].mean() > 0.99
    chosen = np.concatenate(g.batches)
    assert len(np.unique(chosen)) == len(chosen)
    # every pick adds at least 5% of its texels that no earlier pick covered
    covered = np.zeros_like(wanted)
    for c in chosen:
        t = s.projections[c].texels
        assert np.count_nonzero(~covered[t]) >= 0.05 * len(t)
        covered[t] = True
    again = greedy_batches(s.projections, g.done, wanted, 4)
    assert again.batches == []
    with pytest.raises(ValueError, match="batch_size must be >= 1"):
        greedy_batches(s.projections, g.done, wanted, 0)


def test_a_camera_below_the_overlap_is_taken_alone_when_nothing_else_qualifies(ball):
    cams = candidate_cameras(ball.mesh, np.random.default_rng(5), SETTINGS)[:20]
    s = camera_set(ball.mesh, ball.caster, ball.texels, cams)
    wanted = np.ones(ball.texels.size**2, dtype=bool)
    g = greedy_batches(
        s.projections, np.zeros_like(wanted), wanted, 8, min_overlap=0.2, disjoint=True
    )
    assert g.relaxed >= 1 and len(g.batches[0]) == 1 and g.overlaps[0][0] == 0.0
