"""Patch rendering: the model's view of a mesh from local cameras."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stages.geometry.cameras import Camera
from stages.geometry.patches import render_patches, to_patch_batch
from stages.geometry.raycast import RayCaster
from tests.geometry.render_meshes import grid_plane


def _plane_cameras(size: int = 16) -> list[Camera]:
    return [
        Camera((0.0, 0.0, 0.5), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 0.6, size, size),
        Camera((0.1, 0.0, 0.4), (0.1, 0.0, 0.0), (1.0, 1.0, 0.0), 0.5, size, size),
    ]


def test_patches_of_a_plane_have_camera_frame_normals_and_known_masks():
    plane = grid_plane(8)
    caster = RayCaster(plane)
    texture = np.zeros((32, 32, 3), np.float32)
    texture[..., 0] = 0.25
    alpha = np.zeros((32, 32), np.float32)
    alpha[:, :16] = 1.0  # the left half of the UV square (x < 0) is known
    p = render_patches(plane, caster, _plane_cameras(), texture, alpha)
    assert p.albedo.shape == (2, 16, 16, 3) and p.known.shape == (2, 16, 16)
    assert p.coverage.min() == 1.0  # the plane fills both views
    np.testing.assert_allclose(p.normals[..., 2], 1.0, atol=1e-5)  # facing the cameras
    assert np.abs(p.positions[0, 8, 8]).max() < 1e-6  # relative to the centre pixel
    np.testing.assert_allclose(p.albedo[..., 0], 0.25, atol=1e-6)
    # known only where every bilinear tap is known: the left columns, minus the boundary
    assert p.known[0, :, :7].min() == 1.0 and p.known[0, :, 9:].max() == 0.0
    assert p.material is None and len(p.gbuffers) == 2


def test_without_a_texture_nothing_is_known_and_without_alpha_everything_is():
    plane = grid_plane(4)
    caster = RayCaster(plane)
    assert render_patches(plane, caster, _plane_cameras()).known.max() == 0.0
    texture = np.full((8, 8, 3), 0.5, np.float32)
    p = render_patches(plane, caster, _plane_cameras(), texture, material_texture=texture[..., :2])
    assert np.array_equal(p.known, p.coverage)
    assert p.material.shape == (2, 16, 16, 2)


def test_to_patch_batch_converts_layouts_and_checks_the_channel():
    plane = grid_plane(4)
    caster = RayCaster(plane)
    texture = np.random.default_rng(0).random((8, 8, 3)).astype(np.float32)
    p = render_patches(plane, caster, _plane_cameras(), texture, material_texture=texture)
    batch = to_patch_batch(p, np.zeros((12, 12, 3)))
    assert batch.albedo.shape == (2, 3, 16, 16) and batch.reference.shape == (3, 12, 12)
    assert torch.equal(batch.albedo[1, :, 3, 5], torch.from_numpy(p.albedo[1, 3, 5]))
    assert torch.equal(batch.normals.permute(0, 2, 3, 1), torch.from_numpy(p.normals))
    assert torch.equal(to_patch_batch(p, np.zeros((4, 4, 3)), "material").albedo, batch.albedo)
    no_material = p._replace(material=None)
    with pytest.raises(ValueError, match="channel 'material' needs a 3-channel material render"):
        to_patch_batch(no_material, np.zeros((4, 4, 3)), "material")
    with pytest.raises(ValueError, match="channel must be 'albedo' or 'material'"):
        to_patch_batch(p, np.zeros((4, 4, 3)), "normals")


def test_patch_cameras_must_share_one_square_size():
    plane = grid_plane(4)
    cams = _plane_cameras(16)[:1] + _plane_cameras(8)[:1]
    with pytest.raises(ValueError, match="must all be square and of one size"):
        render_patches(plane, RayCaster(plane), cams)
    with pytest.raises(ValueError, match="alpha_texture was given without albedo_texture"):
        render_patches(plane, RayCaster(plane), cams[:1], alpha_texture=np.ones((4, 4)))
