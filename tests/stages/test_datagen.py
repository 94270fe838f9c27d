"""The data-generation stages on the smoke mesh: views, ground truth, de-lighting, partial
textures and patch shards (issue 4's tests)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from stages.dataset.shards import PatchShards, pick_patches, torch_nchw
from stages.geometry.cameras import Camera
from stages.geometry.patches import render_patches
from stages.geometry.raycast import RayCaster
from stages.io.artifacts import read_cameras, read_split
from stages.io.images import read_image
from stages.io.mesh_artifact import load_prepared
from stages.views.features import conditioning_features

from .conftest import run_smoke, smoke_params

PATCHES = smoke_params("build_patches")
PATCH, C = PATCHES.patch_size, PATCHES.patch_size // 2  # side and centre pixel


def test_every_view_has_ground_truth_and_delighting_beats_the_lit_image(smoke_data):
    views = smoke_data.path("generate_views", "views")
    index = json.loads((views / "index.json").read_text())
    assert index["ground_truth"] and len(index["views"]) >= 6
    gt = smoke_data.path("generate_views", "ground_truth")
    delit = smoke_data.path("delight", "delit_views")
    controls = smoke_data.path("render_controls", "controls")
    lit_err, delit_err = [], []
    for view in index["views"]:
        texture = read_image(gt / view / "texture.png")
        assert texture.shape == (256, 256, 3) and texture.max() > 0.05
        albedo = read_image(views / view / "albedo.png")[..., :3]
        lit = read_image(views / view / "image.png")[..., :3]
        mask = read_image(controls / view / "mask.png", srgb=False)[..., 0] > 0.5
        est = read_image(delit / view / "albedo.png")[..., :3]
        lit_err.append(np.abs(lit - albedo)[mask].mean())
        delit_err.append(np.abs(est - albedo)[mask].mean())
    # De-lighting removes most of the shading error on the procedural views.
    assert np.mean(delit_err) < np.mean(lit_err) / 2, (delit_err, lit_err)


def test_partial_textures_cover_the_views_and_weights_are_normalised(smoke_data):
    partial = smoke_data.path("backproject", "partial_textures")
    index = json.loads((partial / "index.json").read_text())
    prepared = load_prepared(smoke_data.path("prepare_mesh", "mesh"))
    gt = smoke_data.path("generate_views", "ground_truth")
    for view in index["views"]:
        alpha = read_image(partial / view / "alpha.png", srgb=False)[..., 0] > 0.5
        assert 0.05 < alpha.mean() < 0.6
        weights = np.load(partial / view / "face_weights.npy")
        assert weights.shape == (len(prepared.mesh.faces),)
        assert abs(weights.sum() - 1) < 1e-4 and weights.min() >= 0
        # The back-projected de-lit albedo is close to the view's ground-truth texture.
        texture = read_image(partial / view / "texture.png")
        truth = read_image(gt / view / "texture.png")
        assert np.abs(texture - truth)[alpha].mean() < 0.08


def test_shards_are_readable_with_the_documented_shapes_and_frames(smoke_data):
    shards = PatchShards(smoke_data.path("build_patches", "patch_shards"))
    split = read_split(smoke_data.path("sample_cameras", "split"))
    train = shards.views("train")
    assert {e["view"] for e in train} <= set(split["train"]) and len(train) >= 4
    assert not {e["view"] for e in shards.views("eval")} & set(split["test"])
    view = shards.load_view(train[0]["shard"])
    n = train[0]["count"]
    assert view.albedo.shape == (n, PATCH, PATCH, 3) and view.known.shape == (n, PATCH, PATCH)
    assert view.normals.shape == view.positions.shape == (n, PATCH, PATCH, 3)
    assert view.reference.shape == (PATCHES.reference_size, PATCHES.reference_size, 3)
    assert set(np.unique(view.known)) <= {0.0, 1.0} and (view.known <= view.coverage).all()
    assert (view.albedo[view.known == 0] == 0).all()
    # Centre: the normal faces the camera and positions are relative to the centre pixel's point.
    # The camera sits on the interpolated normal at the sampled point, on the optical axis, which
    # passes through the corner of the four centre pixels: their mean normal faces the camera up
    # to the surface's curvature across one pixel (median 0.005 measured at 32 px).
    centre = (view.coverage[:, C - 1:C + 1, C - 1:C + 1] > 0).all(axis=(1, 2))
    assert centre.mean() > 0.8
    normal = view.normals[centre, C - 1:C + 1, C - 1:C + 1].astype(np.float64).mean(axis=(1, 2))
    deviation = np.linalg.norm(normal / np.linalg.norm(normal, axis=1, keepdims=True) - [0, 0, 1],
                               axis=1)
    assert np.median(deviation) < 0.01 and deviation.max() < 0.1
    assert np.abs(view.positions[centre, C, C]).max() < 1e-3
    norms = np.linalg.norm(view.normals[view.coverage > 0], axis=-1)
    assert np.allclose(norms, 1, atol=2e-3)  # float16 storage
    known = view.known.sum(axis=(1, 2)) / np.maximum(view.coverage.sum(axis=(1, 2)), 1)
    assert known.min() >= 0.3  # min_known


def test_each_patch_carries_a_held_out_surface_prior(smoke_data):
    shards = PatchShards(smoke_data.path("build_patches", "patch_shards"))
    shard = shards.views("train")[0]["shard"]
    view = shards.load_view(shard)
    prior, albedo = view.prior.astype(np.float32), view.albedo.astype(np.float32)
    assert prior.shape == albedo.shape and np.isfinite(prior).all()
    assert prior.min() >= 0.0 and prior.max() <= 1.0
    assert (prior[view.coverage == 0] == 0).all() and prior[view.coverage > 0].max() > 0.05
    # Held out: not the albedo it predicts (as a copy would be), yet nearer to it than the
    # view's mean known colour.
    known = view.known > 0
    error = np.abs(prior - albedo)[known].mean()
    mean_error = np.abs(albedo[known] - albedo[known].mean(axis=0)).mean()
    assert 0.01 < error < mean_error, (error, mean_error)
    # A surface batch shows the stored prior wherever the patch hits the mesh; a geometry
    # batch the mean of its patches of nearest geometry.
    picks = pick_patches(view, np.random.default_rng(0), 8, "random")
    surface = shards.view_batch(shard, np.random.default_rng(0), 8, "random", 8, "surface")
    assert torch.equal(surface.prior, torch_nchw(view.prior[picks]))
    assert torch.equal(surface.prior_weight, torch_nchw(view.coverage[picks]))
    geometry = shards.view_batch(shard, np.random.default_rng(0), 8, "random", 8, "geometry")
    assert torch.equal(geometry.albedo, surface.albedo)
    assert not torch.equal(geometry.prior, surface.prior)
    assert shards.view_batch(shard, np.random.default_rng(0), 8, "random", 0, "surface"
                             ).prior is None
    # mixed: the same patches, with one of the two priors per batch
    drawn = []
    for seed in range(8):
        def batch(kind, seed=seed):
            return shards.view_batch(shard, np.random.default_rng(seed), 8, "random", 8, kind)
        mixed, alone = batch("mixed"), {k: batch(k) for k in ("surface", "geometry")}
        (kind,) = [k for k, b in alone.items() if torch.equal(b.prior, mixed.prior)]
        assert torch.equal(mixed.albedo, alone[kind].albedo)
        drawn.append(kind)
    assert set(drawn) == {"surface", "geometry"}, drawn
    # prior_dropout: that share of the batches shows no prior, the rest the same priors
    dropped = []
    for seed in range(12):
        def batch(dropout, seed=seed):
            return shards.view_batch(shard, np.random.default_rng(seed), 8, "random", 8,
                                     "surface", dropout)
        kept, maybe = batch(0.0), batch(0.5)
        assert torch.equal(maybe.albedo, kept.albedo)
        assert maybe.prior is None or torch.equal(maybe.prior, kept.prior)
        dropped.append(maybe.prior is None)
        assert batch(1.0).prior is None
    assert 0 < sum(dropped) < len(dropped), dropped
    with pytest.raises(ValueError, match="prior_dropout is a share of batches: give 0 to 1"):
        shards.batch("train", 7, 3, 8, prior=8, prior_dropout=1.5)
    with pytest.raises(ValueError, match="unknown prior kind 'nearest'"):
        shards.batch("train", 7, 3, 8, prior=8, prior_kind="nearest")


def test_each_patch_carries_the_surface_features_of_its_points(smoke_data):
    shards = PatchShards(smoke_data.path("build_patches", "patch_shards"))
    shard = shards.views("train")[0]["shard"]
    view = shards.load_view(shard)
    features = view.features.astype(np.float32)
    assert features.shape == (*view.coverage.shape, 5)
    assert features.min() >= -1.0 and features.max() <= 1.0
    assert (features[view.coverage == 0] == 0).all()
    # what a render of the mesh's conditioning features by the patch's own camera gives
    mesh = load_prepared(smoke_data.path("prepare_mesh", "mesh")).mesh
    cameras = [Camera.from_dict(m["camera"]) for m in view.metas[:4]]
    again = render_patches(mesh, RayCaster(mesh), cameras, features=conditioning_features(mesh))
    assert np.abs(again.features - features[:4]).max() < 2e-3  # float16 storage
    # the height channel varies over the mesh, so the features are not a constant
    assert np.ptp(features[..., 4][view.coverage > 0]) > 0.5
    picks = pick_patches(view, np.random.default_rng(0), 8, "random")
    batch = shards.view_batch(shard, np.random.default_rng(0), 8, "random", 0, "surface")
    assert torch.equal(batch.features, torch_nchw(view.features[picks]))


def test_a_batch_comes_from_one_view_and_depends_on_seed_and_step_only(smoke_data):
    folder = smoke_data.path("build_patches", "patch_shards")
    shards = PatchShards(folder)
    a = shards.batch("train", 7, 3, 8)
    b = PatchShards(folder).batch("train", 7, 3, 8)
    assert a.albedo.shape == (8, 3, PATCH, PATCH)
    assert all(np.array_equal(getattr(a, f), getattr(b, f))
               for f in ("albedo", "known", "normals", "positions", "reference"))
    references = {shards.batch("train", 7, s, 8).reference.sum().item() for s in range(40)}
    assert len(references) > 1  # several views used


def test_same_seed_gives_identical_bytes(smoke_data, tmp_path):
    again = run_smoke(tmp_path / "again", ["build_patches"])
    for instance, output in [("generate_views", "views"), ("generate_views", "ground_truth"),
                             ("delight", "delit_views"), ("backproject", "partial_textures"),
                             ("build_patches", "patch_shards")]:
        assert (again.nodes[instance].outputs[output]["digest"]
                == smoke_data.nodes[instance].outputs[output]["digest"]), instance


def test_cameras_and_split(smoke_data):
    cameras = read_cameras(smoke_data.path("sample_cameras", "cameras"))
    split = read_split(smoke_data.path("sample_cameras", "split"))
    p = smoke_params("sample_cameras")
    assert len(cameras) == p.count
    assert sorted(split["train"] + split["eval"] + split["test"]) == sorted(cameras)
    assert len(split["test"]) == max(1, round(p.count * p.test_fraction))
    assert len(split["eval"]) == max(1, round(p.count * p.eval_fraction))
    for cam in cameras.values():
        assert abs(np.linalg.norm(cam.position) - np.sqrt(3) / 2 / np.sin(cam.fov_y / 2)) < 1e-9
