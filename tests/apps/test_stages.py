"""The complete, make_brush and fill stages end to end, with a tiny model trained for a few
steps, on artifacts in the upstream formats."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from stages.apps.artifacts import read_texture_folder
from stages.apps.brush import load_brush
from stages.complete import CompleteParams, complete
from stages.fill import FillParams, fill
from stages.io.images import read_image, write_png
from stages.io.mesh_files import load_mesh_file
from stages.make_brush import MakeBrushParams, make_brush
from tests.apps.scenes import bumpy_ball, true_texture
from tests.apps.upstream import write_prepared, write_view_artifacts
from tests.media import mp4_stream
from tests.runstage import run_stage

SIZE = 64  # texture side
FAST = {"steps": 4, "sync_steps": 2, "renoise_steps": 3}
# The tiny models predict no better than the mean colour, so the default shrinkage (`model`)
# would make every completion that mean: the tests of the passes and priors turn it off, and
# the tests of one post-process turn the others off.
PLAIN = {**FAST, "shrink": "none", "detail": "none", "continuation": "none"}


def _run(stage, params, inputs: dict, tmp: Path, name: str, seed: int = 7) -> dict[str, Path]:
    return run_stage(stage, params, inputs, tmp / name, seed=seed)


def _complete_each(inputs: dict, model: Path, tmp: Path, field: str, modes, **params) -> dict:
    """One-pass completions with 16 brush patches, one per value of parameter `field`: the
    texture folders read, by value."""
    return {mode: read_texture_folder(_run(
        complete, CompleteParams(brush_patches=16, passes=1, **{field: mode}, **params),
        {**inputs, "model": model}, tmp, f"{field}_{mode}")["texture"]) for mode in modes}


@pytest.fixture(scope="module")
def upstream(tmp_path_factory):
    root = tmp_path_factory.mktemp("upstream")
    ball = bumpy_ball()
    mesh = write_prepared(root / "mesh", ball, true_texture(SIZE), SIZE)
    return {"mesh": root / "mesh", **write_view_artifacts(root, mesh, SIZE)}, mesh


@pytest.fixture(scope="module")
def completed(upstream, tiny_model_folder, tmp_path_factory):
    inputs, _ = upstream
    tmp = tmp_path_factory.mktemp("complete")
    params = CompleteParams(brush_patches=16, **PLAIN)
    return _run(complete, params, {**inputs, "model": tiny_model_folder}, tmp, "complete")


def test_complete_writes_a_full_texture_and_a_preview(completed, upstream):
    _, mesh = upstream
    texture = read_texture_folder(completed["texture"])
    assert texture.albedo.shape == (SIZE, SIZE, 3) and texture.material is None
    cov = texture.coverage
    fractions = cov["known"] + cov["model"] + cov["dilation"] + cov["hole_fill"] + cov["empty"]
    assert fractions == pytest.approx(1.0) and cov["empty"] == 0.0
    assert cov["model"] > 0.5 and cov["view"] == "view-0002" and cov["relaxed"] == 0
    assert cov["passes"] == 4 and cov["batches"] >= 4
    assert cov["prior"] == "none"  # the tiny model was trained without a geometry prior
    from stages.apps.coverage import texel_map

    mapped = texel_map(mesh, SIZE).mapped
    assert texture.alpha[mapped].min() == 1.0
    preview = read_image(completed["preview"])
    assert preview.shape[0] > 256 and preview.shape[1] >= 3 * 256


def test_complete_passes_average_only_what_the_model_made(completed, upstream,
                                                          tiny_model_folder, tmp_path):
    inputs, _ = upstream
    params = CompleteParams(brush_patches=16, passes=1, **PLAIN)
    one = read_texture_folder(_run(complete, params, {**inputs, "model": tiny_model_folder},
                                   tmp_path, "one")["texture"])
    four = read_texture_folder(completed["texture"])
    known = read_image(inputs["partial_textures"] / "view-0002" / "alpha.png",
                       srgb=False)[..., 0] > 0.5
    assert one.coverage["passes"] == 1 and one.coverage["batches"] < four.coverage["batches"]
    assert np.abs(one.albedo - four.albedo)[known].max() < 1e-4  # 16-bit PNG rounding
    assert np.abs(one.albedo - four.albedo)[~known & (four.alpha > 0)].mean() > 1e-3


def test_complete_shows_a_prior_model_the_surface_prior_or_the_geometry_prior(
        upstream, tiny_prior_model_folder, tmp_path):
    inputs, _ = upstream
    done = _complete_each(inputs, tiny_prior_model_folder, tmp_path, "prior",
                          ("surface", "geometry"), **PLAIN)
    assert [done[prior].coverage["prior"] for prior in done] == ["surface", "geometry"]
    known = read_image(inputs["partial_textures"] / "view-0002" / "alpha.png",
                       srgb=False)[..., 0] > 0.5
    a, b = done["surface"].albedo, done["geometry"].albedo
    assert np.abs(a - b)[known].max() < 1e-4  # known texels kept either way
    assert np.abs(a - b)[~known & (done["surface"].alpha > 0)].mean() > 1e-3  # the prior counts


@pytest.mark.parametrize("shrink", ["surface", "model"])
def test_complete_shrink_moves_only_the_new_texels_toward_the_mean_by_its_weight(
        upstream, tiny_model_folder, tmp_path, shrink):
    inputs, mesh = upstream
    done = _complete_each(inputs, tiny_model_folder, tmp_path, "shrink", ("none", shrink),
                          detail="none", continuation="none", **FAST)
    weight = done[shrink].coverage["shrink_weight"]
    # below 1 (the scene's texture does not follow curvature, and the tiny model predicts it
    # no better than the mean), so the check bites
    assert done["none"].coverage["shrink_weight"] is None and 0.0 <= weight < 1.0, weight
    from stages.apps.coverage import texel_map

    mapped = texel_map(mesh, SIZE).mapped
    known = read_image(inputs["partial_textures"] / "view-0002" / "alpha.png",
                       srgb=False)[..., 0] > 0.5
    plain, shrunk = done["none"].albedo, done[shrink].albedo
    assert np.abs(plain - shrunk)[known].max() < 1e-4  # 16-bit PNG rounding
    mean = plain[known & mapped].mean(axis=0)
    new = ~known & mapped
    # the passes' draws are those of the run without shrinkage: only the weight differs
    np.testing.assert_allclose(shrunk[new], mean + weight * (plain[new] - mean), atol=2e-4)


@pytest.mark.parametrize("donor", ["surface_kriging", "geometry_nn"])
def test_complete_detail_adds_detail_to_the_new_texels_only(upstream, tiny_model_folder,
                                                            tmp_path, donor):
    from stages.apps.coverage import texel_map
    from stages.apps.detail import bands

    inputs, mesh = upstream
    # with the default shrinkage, the tiny model's completion is close to the flat mean colour:
    # less detail than the known texels have, so the transfer has something to add
    done = _complete_each(inputs, tiny_model_folder, tmp_path, "detail", ("none", donor),
                          continuation="none", **FAST)
    gains = done[donor].coverage["detail_gains"]
    assert done["none"].coverage["detail_gains"] is None
    assert len(gains) == 4 and all(0.0 <= g <= 1.0 for g in gains) and max(gains) > 0, gains
    mapped = texel_map(mesh, SIZE).mapped
    known = read_image(inputs["partial_textures"] / "view-0002" / "alpha.png",
                       srgb=False)[..., 0] > 0.5
    plain, detailed = done["none"].albedo, done[donor].albedo
    new = ~known & mapped
    assert np.abs(plain - detailed)[known | ~mapped].max() < 1e-4  # 16-bit PNG rounding
    # the same completion underneath, with more detail in the new texels
    energy = {m: sum(float((b[new] ** 2).mean()) for b in bands(t, mapped, (1, 2, 4, 8)))
              for m, t in (("none", plain), (donor, detailed))}
    assert energy[donor] > 1.5 * energy["none"], energy
    assert np.abs(plain - detailed)[new].mean() > 1e-3


def test_complete_refuses_detail_scales_that_do_not_increase():
    with pytest.raises(ValueError, match="detail_scales must be increasing positive texels"):
        CompleteParams(detail_scales=[4, 2])
    with pytest.raises(ValueError, match="detail_scales must be increasing positive texels"):
        CompleteParams(detail_scales=[0, 2])


def test_complete_continuation_adds_the_kriged_residual_to_the_new_texels_only(
        upstream, tiny_model_folder, tmp_path):
    from stages.apps.coverage import texel_map
    from stages.baselines.surface import SurfaceData
    from stages.baselines.surface_kriging import regression_kriging

    inputs, mesh = upstream
    done = _complete_each(inputs, tiny_model_folder, tmp_path, "continuation",
                          ("none", "kriging"), shrink="none", detail="none", **FAST)
    fitted = done["kriging"].coverage["continuation"]
    assert done["none"].coverage["continuation"] is None
    assert set(fitted) == {"length", "sill", "nugget"} and fitted["length"] > 0
    assert fitted["sill"] > 0 and fitted["nugget"] > 0
    raster = texel_map(mesh, SIZE).raster
    partial = inputs["partial_textures"] / "view-0002"
    texture = read_image(partial / "texture.png")[..., :3]
    alpha = read_image(partial / "alpha.png", srgb=False)[..., 0]
    plain, continued = done["none"].albedo, done["kriging"].albedo
    known, mapped = alpha > 0, raster.mask
    assert np.abs(plain - continued)[known | ~mapped].max() < 1e-4  # 16-bit PNG rounding
    # the same completion underneath, plus the correction the stage's generator makes
    _, correction, _ = regression_kriging(texture, known, SurfaceData(mesh, raster),
                                          rng=np.random.default_rng([7, 6]))
    new = mapped & ~known
    np.testing.assert_allclose(continued[new], np.clip(plain[new] + correction[new], 0, 1),
                               atol=2e-4)
    assert np.abs(correction[new]).mean() > 1e-3


def test_complete_skips_the_shrink_and_says_why_when_the_held_out_pass_cannot_run(
        upstream, tiny_model_folder, tmp_path, monkeypatch):
    import stages.apps.brush as brush

    inputs, _ = upstream
    calls, real = [], brush.brush_from_view

    def brush_from_view(*args, **kwargs):  # the pass's brush, then the held-out pass's fails
        calls.append([np.array(a) for a in args[2:6]])  # texture, alpha, face weights, reference
        if len(calls) > 1:
            raise ValueError("no sampled patch is 50% covered and known enough")
        return real(*args, **kwargs)

    monkeypatch.setattr(brush, "brush_from_view", brush_from_view)
    params = CompleteParams(brush_patches=16, passes=1, shrink="model", **FAST)
    done = read_texture_folder(_run(complete, params, {**inputs, "model": tiny_model_folder},
                                    tmp_path, "skipped")["texture"])
    assert len(calls) == 2 and done.coverage["shrink_weight"] is None
    # The held-out pass is shown neither the hidden texels, nor their faces, nor their pixels.
    (_, alpha, weights, reference), (texture2, alpha2, weights2, reference2) = calls
    hidden = (alpha > 0) & (alpha2 == 0)
    assert hidden.any() and not (alpha2 > alpha).any() and not texture2[hidden].any()
    assert (weights2 <= weights).all() and weights2.sum() < weights.sum()
    assert np.abs(reference - reference2).max() > 0 and (reference2 <= reference + 1e-6).all()
    assert "held-out pass could not run" in done.coverage["shrink_skipped"]
    assert "no sampled patch" in done.coverage["shrink_skipped"]


def test_complete_refuses_a_held_out_shrink_after_adaptation(upstream, tiny_model_folder,
                                                             tmp_path):
    inputs, _ = upstream
    params = CompleteParams(brush_patches=16, passes=1, shrink="model", adapt_steps=2, **FAST)
    with pytest.raises(ValueError, match="adapt_steps trains on those texels"):
        _run(complete, params, {**inputs, "model": tiny_model_folder}, tmp_path, "adapted")


def test_complete_at_another_texture_size(upstream, tiny_model_folder, tmp_path):
    inputs, _ = upstream
    params = CompleteParams(
        brush_patches=8, texture_size=48, steps=2, sync_steps=0, renoise_steps=2
    )
    out = _run(complete, params, {**inputs, "model": tiny_model_folder}, tmp_path, "c48")
    assert read_texture_folder(out["texture"]).albedo.shape == (48, 48, 3)


def test_make_brush_from_each_source(upstream, tmp_path):
    inputs, _ = upstream
    view = _run(make_brush, MakeBrushParams(patches=6, resolution=16), inputs, tmp_path, "v")
    assert load_brush(view["brush"]).source == "view"
    faces = tmp_path / "faces.txt"
    weights = np.load(inputs["partial_textures"] / "view-0002" / "face_weights.npy")
    faces.write_text(" ".join(str(f) for f in np.flatnonzero(weights > 0)[:40]))
    guided = _run(
        make_brush,
        MakeBrushParams(patches=6, resolution=16, faces=faces, min_known=0.5),
        inputs,
        tmp_path,
        "g",
    )
    assert load_brush(guided["brush"]).info["faces"] == 40
    material = tmp_path / "bricks"
    material.mkdir()
    write_png(material / "bricks_albedo.png", np.full((8, 8, 3), 0.4))
    write_png(material / "bricks_roughness.png", np.full((8, 8), 0.6), srgb=False)
    mat = _run(
        make_brush,
        MakeBrushParams(source="material", material=material, patches=4, resolution=16),
        inputs,
        tmp_path,
        "m",
    )
    brush = load_brush(mat["brush"])
    assert brush.source == "material" and brush.material is not None
    mesh = _run(
        make_brush, MakeBrushParams(source="mesh", patches=4, resolution=16), inputs, tmp_path, "t"
    )
    assert load_brush(mesh["brush"]).source == "mesh"


def test_make_brush_from_a_region_of_a_texture_folder_samples_only_it(upstream, tmp_path):
    from stages.apps.artifacts import TextureArtifact, write_texture_folder
    from stages.apps.coverage import texel_map

    inputs, mesh = upstream
    # a texture red on the faces of one half of the ball and blue elsewhere
    texels = texel_map(mesh, SIZE)
    red_faces = np.flatnonzero(mesh.vertices[mesh.faces].mean(axis=1)[:, 0] > 0.1)
    red = np.isin(texels.raster.face_id, red_faces)
    albedo = np.where(red[..., None], [0.8, 0.1, 0.1], [0.1, 0.1, 0.8]).astype(np.float32)
    folder = tmp_path / "texture"
    write_texture_folder(folder, TextureArtifact(albedo, np.ones((SIZE, SIZE), np.float32), {}))
    faces = tmp_path / "faces.txt"
    faces.write_text(" ".join(str(f) for f in red_faces[:60]))
    params = MakeBrushParams(source="mesh", texture=folder, faces=faces, patches=6, resolution=16,
                             distance=0.1)
    brush = load_brush(_run(make_brush, params, inputs, tmp_path, "region")["brush"])
    assert brush.source == "mesh" and brush.info["faces"] == 60
    on = brush.coverage > 0
    colours = brush.albedo[on]
    assert (colours[:, 0] > colours[:, 2]).mean() > 0.8  # the red region's texture, mostly
    with pytest.raises(ValueError, match="texture is only read by source 'mesh'"):
        MakeBrushParams(source="view", texture=folder)
    with pytest.raises(ValueError, match="faces are read by sources 'view' and 'mesh'"):
        MakeBrushParams(source="material", material=tmp_path, faces=faces)


def test_make_brush_errors_name_the_fix(upstream, tmp_path):
    inputs, _ = upstream
    with pytest.raises(ValueError, match="source 'material' needs material"):
        MakeBrushParams(source="material")
    with pytest.raises(ValueError, match="view is only read by source 'view'"):
        MakeBrushParams(source="mesh", view="view-0001")
    untextured = tmp_path / "untextured"
    write_prepared(untextured, bumpy_ball(), None, SIZE)
    with pytest.raises(ValueError, match="the mesh has no texture to make a brush from"):
        _run(
            make_brush,
            MakeBrushParams(source="mesh", patches=4, resolution=16),
            {**inputs, "mesh": untextured},
            tmp_path,
            "u",
        )
    with pytest.raises(ValueError, match="source 'view' needs the partial_textures and cameras"):
        _run(
            make_brush,
            MakeBrushParams(patches=4, resolution=16),
            {**inputs, "partial_textures": None},
            tmp_path,
            "n",
        )


@pytest.fixture(scope="module")
def brush_folder(upstream, tmp_path_factory):
    inputs, _ = upstream
    tmp = tmp_path_factory.mktemp("brush")
    return _run(
        make_brush, MakeBrushParams(source="mesh", patches=8, resolution=16), inputs, tmp, "b"
    )["brush"]


def test_fill_on_a_completed_texture_changes_only_the_selection(
    upstream, completed, tiny_model_folder, brush_folder, tmp_path
):
    inputs, mesh = upstream
    centres = mesh.triangles.mean(axis=1)
    faces = np.flatnonzero(np.linalg.norm(centres - centres[10], axis=1) < 0.2)
    faces_file = tmp_path / "faces.txt"
    faces_file.write_text("\n".join(map(str, faces)))
    params = FillParams(faces=faces_file, blend_margin=2, **FAST)
    out = _run(
        fill,
        params,
        {
            "mesh": inputs["mesh"],
            "model": tiny_model_folder,
            "brush": brush_folder,
            "texture": completed["texture"],
        },
        tmp_path,
        "fill",
    )
    before = read_image(completed["texture"] / "albedo.png", srgb=False)
    after = read_image(out["texture"] / "albedo.png", srgb=False)
    from stages.apps.coverage import texel_map
    from stages.apps.fill import blend_weights, selection_from_faces

    selection = selection_from_faces(texel_map(mesh, SIZE), faces)
    untouched = blend_weights(selection, 2) == 0
    assert np.array_equal(before[untouched], after[untouched])  # the PNG codes themselves
    assert not np.array_equal(before[selection], after[selection])
    cov = json.loads((out["texture"] / "coverage.json").read_text())
    assert cov["empty"] == 0.0 and cov["texels"] == selection.sum()
    assert (out["texture"] / "alpha.png").read_bytes() == (
        completed["texture"] / "alpha.png"
    ).read_bytes()
    assert read_image(out["preview"]).shape[1] == 3 * 256
    assert mp4_stream(out["before_after"]) == ("h264", 24, (512, 256))


def test_fill_from_a_uv_mask_and_of_the_material_channel(upstream, tiny_model_folder, tmp_path):
    inputs, _ = upstream
    material = tmp_path / "metal"
    material.mkdir()
    write_png(material / "metal_basecolor.png", np.full((8, 8, 3), 0.7))
    write_png(material / "metal_metallic.png", np.full((8, 8), 1.0), srgb=False)
    brush = _run(
        make_brush,
        MakeBrushParams(source="material", material=material, patches=4, resolution=16),
        inputs,
        tmp_path,
        "mb",
    )["brush"]
    mask = np.zeros((32, 32))
    mask[20:, :12] = 1.0
    write_png(tmp_path / "mask.png", mask, srgb=False)
    params = FillParams(uv_mask=tmp_path / "mask.png", channel="material", **FAST)
    out = _run(
        fill,
        params,
        {"mesh": inputs["mesh"], "model": tiny_model_folder, "brush": brush, "texture": None},
        tmp_path,
        "fm",
    )
    texture = read_texture_folder(out["texture"])
    assert texture.material.shape == (SIZE, SIZE, 3) and texture.albedo.max() == 0.0
    assert texture.material[SIZE // 2 + 8 :, : SIZE // 4].max() > 0.0
    assert texture.material[: SIZE // 2 - 4].max() == 0.0  # nothing outside the mask's margin
    assert texture.coverage["channel"] == "material"
    assert mp4_stream(out["before_after"])[:2] == ("h264", 24)


def test_fill_transfers_a_model_trained_on_another_mesh(
    shared_meshes, tiny_model_folder, brush_folder, tmp_path
):
    """The tiny model was trained on the ball; it fills spot (mesh N != M)."""
    source = load_mesh_file(shared_meshes / "spot" / "spot.obj")
    from stages.geometry.prepare import prepare_mesh
    from stages.io.mesh_artifact import load_prepared, save_prepared

    save_prepared(tmp_path / "spot", prepare_mesh(source, texture_size=SIZE))
    spot = load_prepared(tmp_path / "spot").mesh
    centres = spot.triangles.mean(axis=1)
    faces = np.flatnonzero(np.linalg.norm(centres - centres[0], axis=1) < 0.1)
    (tmp_path / "faces.txt").write_text(" ".join(map(str, faces)))
    params = FillParams(faces=tmp_path / "faces.txt", steps=2, sync_steps=1, renoise_steps=2)
    out = _run(
        fill,
        params,
        {
            "mesh": tmp_path / "spot",
            "model": tiny_model_folder,
            "brush": brush_folder,
            "texture": None,
        },
        tmp_path,
        "spot",
    )
    cov = read_texture_folder(out["texture"]).coverage
    assert cov["empty"] == 0.0 and cov["model"] > 0.5


def test_fill_params_need_exactly_one_selection(tmp_path):
    with pytest.raises(ValueError, match=r"give exactly one of faces .* or uv_mask"):
        FillParams()
    (tmp_path / "f.txt").write_text("1")
    with pytest.raises(ValueError, match="give exactly one of faces"):
        FillParams(faces=tmp_path / "f.txt", uv_mask=tmp_path / "f.txt")
