"""Views coarser than the texture (the issue's pairing: 128 px views into a 512^2 texture): the
backproject stage closes the holes of a pixel's size that untrusted pixels leave, and a brush of
32 px patches at distance 0.25 comes from the partial texture at its default thresholds.

The scene is an ellipsoid with a lattice of bumps. Its one view is de-lit ideally (the true
albedo) except for isolated untrusted pixels (confidence 0), as the SH de-lighter leaves on the
dark specks of a speckled appearance (4-17% of a view's pixels in a measured 24-view run)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np
import pytest

from stages.apps.brush import PatchSampling, brush_from_view, view_reference
from stages.backproject import BackprojectParams, backproject
from stages.geometry.backproject import backproject as back_project
from stages.geometry.backproject import texel_surface
from stages.geometry.cameras import Camera
from stages.geometry.mesh import Mesh
from stages.geometry.raycast import RayCaster, render_gbuffer
from stages.geometry.sampling import sample_global_cameras
from stages.geometry.shapes import bumpy_sphere
from stages.geometry.texture import render_material
from stages.geometry.uvraster import rasterize_uv
from stages.io.images import read_image, write_png
from tests.apps.scenes import true_texture
from tests.apps.upstream import write_prepared
from tests.runstage import run_stage

TEXTURE = 512
VIEW = 128
UNTRUSTED = 0.16  # share of the view's pixels the de-lighting rejects, each on its own


def lattice_ellipsoid(bumps: int = 48, height: float = 0.12, width: float = 0.2) -> Mesh:
    """An ellipsoid (axes 1 : 0.65 : 0.8) with Gaussian bumps on a Fibonacci lattice of
    directions, on the 6-chart cube-sphere of `bumpy_sphere` (no random bumps), scaled into the
    unit cube."""
    base = bumpy_sphere(np.random.default_rng(0), 12, bumps=0)
    direction = base.vertices / np.linalg.norm(base.vertices, axis=1, keepdims=True)
    i = np.arange(bumps) + 0.5
    y = 1.0 - 2.0 * i / bumps
    azimuth = i * math.pi * (3.0 - math.sqrt(5.0))
    ring = np.sqrt(1.0 - y**2)
    centres = np.stack([ring * np.cos(azimuth), y, ring * np.sin(azimuth)], axis=1)
    angle = np.arccos(np.clip(direction @ centres.T, -1.0, 1.0))
    radius = 1.0 + height * np.exp(-((angle / width) ** 2)).sum(axis=1)
    v = direction * radius[:, None] * np.array([1.0, 0.65, 0.8])
    lo, hi = v.min(axis=0), v.max(axis=0)
    return Mesh((v - (lo + hi) / 2) / (hi - lo).max(), base.faces, base.uv)


class Partial(NamedTuple):
    texture: np.ndarray  # (T, T, 3) as backproject wrote it
    alpha: np.ndarray  # (T, T) bool
    face_weights: np.ndarray  # (F,)


class CoarseScene(NamedTuple):
    mesh: Mesh
    caster: RayCaster
    camera: Camera
    truth: np.ndarray  # (T, T, 3)
    mapped: np.ndarray  # (T, T) bool, texels some face covers
    footprint: float  # texels per view pixel
    open: Partial  # backproject with close_holes off (today's partial texture)
    closed: Partial  # with close_holes on (the default)


def _delit_view(root: Path, mesh: Mesh, caster: RayCaster, camera: Camera, truth: np.ndarray,
                untrusted: float) -> Path:
    """delight.delit_views with one view: the true albedo, confidence 0 on isolated pixels."""
    g = render_gbuffer(mesh, camera, caster)
    rejected = np.random.default_rng(1).random(g.mask.shape) < untrusted
    folder = root / "delit_views"
    (folder / "view-0000").mkdir(parents=True)
    write_png(folder / "view-0000" / "albedo.png", render_material(g, truth).albedo, bits=16)
    confidence = (g.mask & ~rejected).astype(np.float32)
    write_png(folder / "view-0000" / "confidence.png", confidence, srgb=False)
    (folder / "index.json").write_text(json.dumps({"views": ["view-0000"]}))
    return folder


def _run_backproject(root: Path, inputs: dict, close: bool) -> Partial:
    out = run_stage(backproject, BackprojectParams(close_holes=close), inputs, root / str(close))
    view = out["partial_textures"] / "view-0000"
    return Partial(
        read_image(view / "texture.png")[..., :3],
        read_image(view / "alpha.png", srgb=False)[..., 0] > 0.5,
        np.load(view / "face_weights.npy"),
    )


def _upstream(root: Path, mesh: Mesh, size: int, resolution: int, untrusted: float):
    truth = true_texture(size)
    working = write_prepared(root / "mesh", mesh, truth, size)
    caster = RayCaster(working)
    camera = sample_global_cameras(24, np.random.default_rng(0), resolution=resolution)[0]
    cameras = root / "cameras.json"
    cameras.write_text(json.dumps({"cameras": [{"id": "view-0000", **camera.to_dict()}]}))
    delit = _delit_view(root, working, caster, camera, truth, untrusted)
    inputs = {"mesh": root / "mesh", "cameras": cameras, "delit_views": delit}
    return working, caster, camera, truth, inputs


@pytest.fixture(scope="module")
def coarse(tmp_path_factory) -> CoarseScene:
    root = tmp_path_factory.mktemp("coarse")
    mesh, caster, camera, truth, inputs = _upstream(
        root, lattice_ellipsoid(), TEXTURE, VIEW, UNTRUSTED
    )
    raster = rasterize_uv(mesh, TEXTURE)
    g = render_gbuffer(mesh, camera, caster)
    angle = math.radians(BackprojectParams().max_angle_deg)
    footprint = back_project(
        texel_surface(mesh, raster), camera, g, g.mask * 1.0, max_angle=angle
    ).footprint
    return CoarseScene(
        mesh, caster, camera, truth, raster.mask, footprint,
        _run_backproject(root, inputs, close=False), _run_backproject(root, inputs, close=True),
    )


def _dotted(alpha: np.ndarray, mapped: np.ndarray) -> int:
    """Unknown covered texels with at least 6 of their 8 neighbours known."""
    known = alpha.astype(np.float32)
    neighbours = cv2.filter2D(known, -1, np.ones((3, 3), np.float32),
                              borderType=cv2.BORDER_CONSTANT) - known
    return int((mapped & ~alpha & (neighbours >= 6)).sum())


def _pixel_holes(alpha: np.ndarray, mapped: np.ndarray, footprint: float) -> int:
    """Holes (4-connected unknown covered texels) at most 1.5 view pixels across."""
    _, _, stats, _ = cv2.connectedComponentsWithStats(
        (mapped & ~alpha).astype(np.uint8), connectivity=4
    )
    extent = np.maximum(stats[1:, cv2.CC_STAT_WIDTH], stats[1:, cv2.CC_STAT_HEIGHT])
    return int((extent <= 1.5 * footprint).sum())


def test_a_coarse_views_pixel_sized_holes_close(coarse):
    s = coarse
    assert 4.0 < s.footprint < 6.5  # 128 px into 512^2: 5.4 texels per pixel on this view
    before, after = s.open.alpha, s.closed.alpha
    assert before.mean() > 0.15  # the view sees a good part of the surface
    # closing only adds texels (it never removes or moves any), and only covered ones
    assert np.all(after >= before) and not np.any(after & ~s.mapped)
    holes_before = _pixel_holes(before, s.mapped, s.footprint)
    holes_after = _pixel_holes(after, s.mapped, s.footprint)
    dotted_before = _dotted(before, s.mapped) / before.sum()
    dotted_after = _dotted(after, s.mapped) / after.sum()
    assert holes_before > 50 and holes_after <= 0.02 * holes_before, (holes_before, holes_after)
    assert dotted_after < 0.5 * dotted_before and dotted_after < 1e-3, (dotted_before,
                                                                        dotted_after)
    # closed texels are about as close to the truth as the texels the view knew
    new = after & ~before
    closed_error = np.abs(s.closed.texture[new] - s.truth[new]).mean() * 255
    known_error = np.abs(s.open.texture[before] - s.truth[before]).mean() * 255
    assert new.sum() > 0.05 * before.sum()
    assert closed_error < 2.0 and known_error < 2.0, (closed_error, known_error)
    # the texels the view knew keep their values
    np.testing.assert_array_equal(s.closed.texture[before], s.open.texture[before])
    np.testing.assert_array_equal(s.closed.face_weights, s.open.face_weights)


def test_a_brush_of_32_px_patches_comes_from_the_closed_partial(coarse):
    s = coarse
    sampling = PatchSampling(count=64, resolution=32, distance=0.25)
    brushes = {}
    for name, part in (("open", s.open), ("closed", s.closed)):
        alpha = part.alpha.astype(np.float32)
        reference = view_reference(s.mesh, s.caster, s.camera, part.texture, alpha)
        brushes[name] = brush_from_view(
            s.mesh, s.caster, part.texture, alpha, part.face_weights, reference,
            np.random.default_rng(0), sampling,
        )
    closed = brushes["closed"]
    assert closed.count == 64
    assert closed.info["min_known"] == 0.9 and closed.info["distance"] == 0.25
    assert len(closed.info["attempts"]) == 1  # the default thresholds were enough
    # today's dotted partial gives few patches at those thresholds (or needs relaxing)
    assert brushes["open"].count < 16 or brushes["open"].info["min_known"] < 0.9


def test_views_as_fine_as_the_texture_give_the_same_partial_textures(tmp_path):
    """256 px into 128^2 (under one texel per pixel): close_holes on or off, same bytes."""
    _, _, _, _, inputs = _upstream(tmp_path, lattice_ellipsoid(), 128, 256, UNTRUSTED)
    outs = {
        close: run_stage(backproject, BackprojectParams(close_holes=close), inputs,
                         tmp_path / str(close))["partial_textures"] / "view-0000"
        for close in (False, True)
    }
    for name in ("texture.png", "alpha.png", "face_weights.npy"):
        assert (outs[False] / name).read_bytes() == (outs[True] / name).read_bytes(), name
