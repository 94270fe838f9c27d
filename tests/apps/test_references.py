"""Reference selection: geometry decides by NNFM on normal renders, colour filters."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from stages.apps.brush import Brush
from stages.apps.references import (
    VGGDescriptor,
    make_descriptor,
    mean_known_colours,
    normal_statistics,
    select_references,
)
from stages.geometry.mesh import Mesh
from stages.geometry.patches import Patches, render_patches
from stages.geometry.raycast import RayCaster
from stages.geometry.sampling import sample_local_cameras
from stages.model.vgg import VGG16Features


def _plane(bumps: int, seed: int, n: int = 48) -> Mesh:
    """A 2 x 2 height field facing +Z: flat, or with `bumps` random Gaussian bumps."""
    rng = np.random.default_rng(seed)
    s = np.linspace(-1.0, 1.0, n + 1)
    x, y = np.meshgrid(s, s, indexing="xy")
    z = np.zeros_like(x)
    for cx, cy in rng.uniform(-0.8, 0.8, size=(bumps, 2)):
        z += 0.06 * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / 0.004)
    v = np.stack([x, y, z], -1).reshape(-1, 3)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    f = np.concatenate(
        [np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)]
    )
    return Mesh(v, f, (v[:, :2] + 1) / 2)


def _patches(mesh: Mesh, count: int, seed: int, colour: float = 0.5) -> Patches:
    centre = np.abs(mesh.triangles.mean(axis=1)[:, :2]).max(axis=1) < 0.6
    cams = sample_local_cameras(
        mesh,
        np.where(centre, mesh.face_areas, 0.0),
        count,
        np.random.default_rng(seed),
        resolution=32,
    ).cameras
    return render_patches(mesh, RayCaster(mesh), cams, np.full((4, 4, 3), colour, np.float32))


def _brush(*parts: Patches) -> Brush:
    def cat(name: str) -> np.ndarray:
        return np.concatenate([getattr(p, name) for p in parts])

    return Brush(
        cat("albedo"),
        cat("known"),
        cat("coverage"),
        cat("normals"),
        cat("positions"),
        reference=np.zeros((8, 8, 3)),
    )


@pytest.fixture(scope="module")
def geometry():
    bumpy_refs = _patches(_plane(120, seed=1), 8, seed=10)
    flat_refs = _patches(_plane(0, seed=2), 8, seed=11)
    brush = _brush(flat_refs, bumpy_refs)  # 0-7 flat, 8-15 bumpy
    targets = {
        "bumpy": _patches(_plane(120, seed=3), 4, seed=12),
        "flat": _patches(_plane(0, seed=4), 4, seed=13),
    }
    return brush, targets


@pytest.mark.parametrize("kind", ["bumpy", "flat"])
def test_references_with_matching_geometry_are_preferred(geometry, kind):
    brush, targets = geometry
    t = targets[kind]
    chosen = select_references(
        normal_statistics(t.normals, t.coverage),
        normal_statistics(brush.normals, brush.coverage),
        4,
    )
    assert len(chosen) == 4 and len(set(chosen.tolist())) == 4
    wanted = range(8, 16) if kind == "bumpy" else range(8)
    assert all(int(c) in wanted for c in chosen), chosen


def test_colour_mismatch_filters_references_before_geometry(geometry):
    brush, targets = geometry
    t = targets["bumpy"]
    # the bumpy references are blue, the flat ones red; the targets' known albedo is red
    colours = np.array([[0.8, 0.1, 0.1]] * 8 + [[0.1, 0.1, 0.8]] * 8)
    target_colours = np.array([[0.75, 0.12, 0.1], [np.nan] * 3, [0.8, 0.1, 0.15], [np.nan] * 3])
    chosen = select_references(
        normal_statistics(t.normals, t.coverage),
        normal_statistics(brush.normals, brush.coverage),
        4,
        target_colours,
        colours,
    )
    assert all(int(c) < 8 for c in chosen)
    # without a known target colour the filter does nothing
    unknown = np.full((4, 3), np.nan)
    chosen = select_references(
        normal_statistics(t.normals, t.coverage),
        normal_statistics(brush.normals, brush.coverage),
        4,
        unknown,
        colours,
    )
    assert all(int(c) >= 8 for c in chosen)
    # asking for more references than pass the filter keeps the closest ones
    chosen = select_references(
        normal_statistics(t.normals, t.coverage),
        normal_statistics(brush.normals, brush.coverage),
        10,
        target_colours,
        colours,
    )
    assert len(chosen) == 10 and set(range(8)) <= set(chosen.tolist())


def test_mean_known_colours_ignore_unknown_pixels():
    colour = np.zeros((2, 4, 4, 3))
    colour[0, :2] = 1.0
    known = np.zeros((2, 4, 4))
    known[0, :2] = 1.0
    out = mean_known_colours(colour, known)
    assert out[0].tolist() == [1.0, 1.0, 1.0] and np.isnan(out[1]).all()


def test_vgg_features_come_from_a_weights_file(geometry, tmp_path):
    brush, _ = geometry
    torch.manual_seed(0)
    state = {f"features.{k}": v for k, v in VGG16Features().state_dict().items()}
    save_file(state, str(tmp_path / "vgg16.safetensors"))
    describe = make_descriptor(tmp_path / "vgg16.safetensors")
    assert isinstance(describe, VGGDescriptor)
    f = describe(brush.normals[:3], brush.coverage[:3])
    assert f.vectors.shape == (3, 64, 256) and f.valid.all()  # 32 px -> 8 x 8 relu3_3 cells
    np.testing.assert_allclose(np.linalg.norm(f.vectors, axis=2), 1.0, atol=1e-4)
    assert make_descriptor(None) is normal_statistics
    with pytest.raises(FileNotFoundError, match="no VGG16 weights"):
        make_descriptor(tmp_path / "missing.safetensors")


def test_descriptors_of_different_kinds_do_not_mix(geometry):
    brush, targets = geometry
    t = targets["flat"]
    vgg = VGGDescriptor(VGG16Features())
    with pytest.raises(ValueError, match="describe both with the same descriptor"):
        select_references(
            normal_statistics(t.normals, t.coverage), vgg(brush.normals[:2], brush.coverage[:2]), 2
        )
