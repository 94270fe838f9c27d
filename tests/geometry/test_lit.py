"""pyrender's lit renders: one camera convention with the Embree G-buffer, PBR highlights, and a
clear error when EGL cannot start."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from stages.geometry import lit
from stages.geometry.lit import LitRenderer, orbit_cameras, turntable
from stages.geometry.raycast import RayCaster, render_gbuffer
from tests.geometry.render_meshes import load_shared, uv_sphere


def test_pyrender_and_embree_agree_on_coverage_and_depth(shared_meshes):
    mesh, texture = load_shared(shared_meshes, "fish")
    caster = RayCaster(mesh)
    with LitRenderer(mesh, texture) as renderer:
        for camera in orbit_cameras(3, size=256, elevation_deg=25.0):
            g = render_gbuffer(mesh, camera, caster)
            colour, depth = renderer.render(camera)
            hit = np.isfinite(depth)
            assert colour.shape == (256, 256, 3) and colour.dtype == np.uint8
            assert 0.02 < g.mask.mean() < 0.9
            assert (hit == g.mask).mean() >= 0.99
            # Depths within 1e-3 of the unit cube where both hit. pyrender reads depth from
            # one sample of its 4x multisampled buffer, up to 0.4 px from the pixel centre
            # the ray caster uses, so on a slope the tolerance adds half a pixel of the
            # depth's slope; where the surface faces the camera 1e-3 holds alone.
            gy, gx = np.gradient(np.where(g.mask, g.depth, np.nan))
            slope = np.abs(gx) + np.abs(gy)
            both = hit & g.mask & np.isfinite(slope)
            error = np.zeros_like(depth)
            error[both] = np.abs(depth[both] - g.depth[both])
            assert (error[both] <= 1e-3 + 0.5 * slope[both]).mean() >= 0.99
            flat = both & (slope < 2e-3)
            assert flat.sum() > 100 and error[flat].max() <= 1e-3


def test_metallic_surfaces_show_highlights_a_dielectric_lacks():
    sphere = uv_sphere()
    albedo = np.full((64, 64, 3), 0.5, np.float32)
    camera = orbit_cameras(1, size=128)[0]
    shiny = np.zeros((64, 64, 3), np.float32)
    shiny[..., 0], shiny[..., 1] = 1.0, 0.15  # metallic 1, roughness 0.15
    matte = np.zeros((64, 64, 3), np.float32)
    matte[..., 1] = 1.0  # metallic 0, roughness 1
    with LitRenderer(sphere, albedo, shiny) as r:
        metal, depth = r.render(camera)
    with LitRenderer(sphere, albedo, matte) as r:
        rough, _ = r.render(camera)
    on = np.isfinite(depth)
    # a polished metal concentrates light: brighter peaks, standing far above its median,
    # where a matte surface's shading is broad
    peak_metal, mid_metal = np.percentile(metal[on].max(axis=1), [99.5, 50])
    peak_rough, mid_rough = np.percentile(rough[on].max(axis=1), [99.5, 50])
    assert peak_metal > peak_rough
    assert peak_metal - mid_metal > 2 * (peak_rough - mid_rough)


def test_turntable_frames_differ_and_frame_the_mesh():
    sphere = uv_sphere()
    albedo = np.zeros((64, 64, 3), np.float32)
    albedo[:, :32] = (0.8, 0.1, 0.1)
    albedo[:, 32:] = (0.1, 0.1, 0.8)
    with LitRenderer(sphere, albedo) as r:  # one renderer, cameras of two sizes
        small, big = (r.render(orbit_cameras(1, size=n)[0])[0] for n in (32, 96))
    assert small.shape == (32, 32, 3) and big.shape == (96, 96, 3)
    frames = turntable(sphere, albedo, frames=4, size=64)
    assert len(frames) == 4 and all(f.shape == (64, 64, 3) for f in frames)
    assert np.abs(frames[0].astype(int) - frames[2].astype(int)).mean() > 5
    edge = np.concatenate([frames[0][0], frames[0][-1], frames[0][:, 0], frames[0][:, -1]])
    assert edge.max() < 20  # the unit cube fits: only background on the border


def test_a_failing_egl_start_is_one_clear_line():
    env = {**os.environ, "PYOPENGL_PLATFORM": "egl", "__EGL_VENDOR_LIBRARY_DIRS": "/nonexistent",
           "__EGL_VENDOR_LIBRARY_FILENAMES": "/nonexistent/none.json"}
    code = ("from stages.geometry.lit import RenderError, start_pyrender\n"
            "try:\n    start_pyrender()\nexcept RenderError as e:\n    print(e)\n")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=120)
    if not out.stdout.strip():
        pytest.skip(f"EGL started without a vendor library here: {out.stderr[-200:]}")
    line = out.stdout.strip()
    assert "\n" not in line and line.startswith("pyrender cannot start an offscreen OpenGL")
    assert line.endswith("install Mesa's EGL with `apt-get install libegl1 libegl-mesa0 "
                         "libgl1 libgl1-mesa-dri libgles2` (or the GPU driver's EGL)")


def test_fresh_renderers_draw_every_light_of_the_rig_identically(monkeypatch):
    # pyrender 0.1.45 draws at most 4 directional lights and, with more, the 4 nearest the mesh:
    # 4 of the 6 dome lights, ties broken in an order that differs between scenes, so fresh
    # renderers differed (by up to 82 levels on the smoke's urchin) and the key, fill and rim
    # lights were never drawn. start_pyrender raises the limit to the rig's 9 lights.
    sphere = uv_sphere()
    albedo = np.random.default_rng(1).random((32, 32, 3), dtype=np.float32)
    camera = orbit_cameras(1, size=96)[0]
    renders = []
    for _ in range(4):
        with LitRenderer(sphere, albedo) as r:
            renders.append(r.render(camera)[0])
    assert all(np.array_equal(renders[0], other) for other in renders[1:])
    (key, _), *others = lit._RIG
    monkeypatch.setattr(lit, "_RIG", ((key, 0.0), *others))
    with LitRenderer(sphere, albedo) as r:
        unkeyed = r.render(camera)[0]
    # the key light (the brightest, above right of the camera) brightens what it faces
    assert renders[0].astype(float).mean() > unkeyed.astype(float).mean() + 5


def test_a_swapped_texture_renders_exactly_as_a_fresh_renderer():
    sphere = uv_sphere()
    rng = np.random.default_rng(0)
    shiny = np.zeros((32, 32, 3), np.float32)
    shiny[..., 0], shiny[..., 1] = 1.0, 0.2  # metallic 1, roughness 0.2
    textures = [(rng.random((32, 32, 3), dtype=np.float32), None),
                (rng.random((64, 64, 3), dtype=np.float32), shiny),
                (np.full((16, 16, 3), 0.3, np.float32), None)]
    camera = orbit_cameras(1, size=64)[0]
    fresh = []
    for albedo, material in textures:
        with LitRenderer(sphere, albedo, material) as r:
            fresh.append(r.render(camera)[0])
    with LitRenderer(sphere, *textures[-1]) as r:
        swapped = []
        for albedo, material in textures:
            r.set_texture(albedo, material)
            swapped.append(r.render(camera)[0])
    assert all(np.array_equal(a, b) for a, b in zip(fresh, swapped, strict=True))
    assert not np.array_equal(swapped[0], swapped[2])  # the swap changed what was drawn
