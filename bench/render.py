"""Rendering throughput: geometry buffers (R_g), texture renders (R_mat), UV rasterisation and
back-projection (R_mat^-1) on spot, fish and a ~94k-face mesh (spot subdivided twice), and
pyrender's lit render of fish (previews, turntables) at 256^2 and 512^2 beside Embree's.

For each mesh and size (64^2, the default patch size, 256^2, 512^2) it times `render_gbuffer`
from 8 local cameras (the paper's patch cameras, d = 0.25, fov 0.6: the surface fills the view,
the slow case) and from 8 global cameras (the whole mesh in view), and Embree's ray casting
alone; then 128 patch cameras of 32^2 on fish rendered one at a time and together
(`render_gbuffers`) and as patches (`render_patches`), and one back-projection of a 512^2 view
into 1024^2 and 2048^2 textures of fish. Each figure is the median over cameras of the best of
`--repeats` runs (other work shares the CPUs, so single runs are noisy). The last line is one
JSON object.

    python bench/render.py [--meshes ../shared/meshes] [--repeats 5] [--clock wall|cpu]

--clock cpu times this process's CPU only, which is steadier when other work shares the CPUs.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from stages.geometry.backproject import backproject, texel_surface
from stages.geometry.cameras import Camera
from stages.geometry.lit import LitRenderer
from stages.geometry.mesh import Mesh
from stages.geometry.patches import render_patches
from stages.geometry.raycast import RayCaster, render_gbuffer, render_gbuffers
from stages.geometry.sampling import sample_global_cameras, sample_local_cameras
from stages.geometry.texture import render_material
from stages.geometry.uvraster import rasterize_uv

REPO = Path(__file__).resolve().parents[1]
SIZES = (64, 256, 512)


def load(folder: Path, name: str, subdivisions: int = 0) -> tuple[Mesh, np.ndarray]:
    """A shared mesh in the unit cube (optionally subdivided, UVs interpolated) and its texture."""
    from PIL import Image

    tm = trimesh.load(folder / name / f"{name}.obj", process=False)
    v, f, uv = np.asarray(tm.vertices), np.asarray(tm.faces), np.asarray(tm.visual.uv)
    for _ in range(subdivisions):
        v, f, attrs = trimesh.remesh.subdivide(v, f, vertex_attributes={"uv": uv})
        uv = attrs["uv"]
    lo, hi = v.min(axis=0), v.max(axis=0)
    mesh = Mesh((v - (lo + hi) / 2) / (hi - lo).max(), f, uv)
    image = Image.open(folder / name / f"{name}_texture.png").convert("RGB")
    return mesh, np.asarray(image, dtype=np.float32) / 255.0


def best_ms(fn: Callable[[], object], repeats: int, clock: Callable[[], float]) -> float:
    fn()
    best = math.inf
    for _ in range(repeats):
        start = clock()
        fn()
        best = min(best, clock() - start)
    return best * 1000.0


def cameras_for(mesh: Mesh, size: int, rng: np.random.Generator) -> dict[str, list[Camera]]:
    local = sample_local_cameras(mesh, mesh.face_areas, 8, rng, (0.25, 0.25), (0.6, 0.6), size)
    glob = sample_global_cameras(8, rng, fov_y=math.radians(40), resolution=size)
    return {"local": local.cameras, "global": glob}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--meshes", type=Path, default=REPO.parent / "shared" / "meshes")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument(
        "--clock",
        choices=("wall", "cpu"),
        default="wall",
        help="cpu: this process's CPU time, steadier when other work shares the CPUs",
    )
    args = ap.parse_args()
    clock = time.perf_counter if args.clock == "wall" else time.process_time
    rng = np.random.default_rng(0)
    results: dict[str, float | int | str] = {}

    meshes = {
        "spot": load(args.meshes, "spot"),
        "fish": load(args.meshes, "fish"),
        "spot_x16": load(args.meshes, "spot", subdivisions=2),
    }
    # 1. Geometry buffers.
    for name, (mesh, _) in meshes.items():
        start = clock()
        caster = RayCaster(mesh)
        build_ms = (clock() - start) * 1000.0
        results[f"{name}_faces"] = len(mesh.faces)
        results[f"{name}_caster_build_ms"] = round(build_ms, 2)
        print(f"{name}: {len(mesh.faces)} faces, RayCaster built in {build_ms:.1f} ms")
        for size in SIZES:
            for kind, cams in cameras_for(mesh, size, rng).items():
                full = [
                    best_ms(
                        lambda c=c, m=mesh, rc=caster: render_gbuffer(m, c, rc), args.repeats, clock
                    )
                    for c in cams
                ]
                embree = []
                for c in cams:
                    rays = c.rays()
                    o, d = rays.origins.reshape(-1, 3), rays.directions.reshape(-1, 3)
                    embree.append(
                        best_ms(lambda o=o, d=d, rc=caster: rc.intersect(o, d), args.repeats, clock)
                    )
                coverage = np.mean([render_gbuffer(mesh, c, caster).mask.mean() for c in cams])
                key = f"{name}_gbuffer_{size}" + ("" if kind == "local" else "_global")
                results[f"{key}_ms"] = round(statistics.median(full), 3)
                results[f"{key}_embree_ms"] = round(statistics.median(embree), 3)
                print(
                    f"  gbuffer {size:3d}^2 {kind:6s}: {statistics.median(full):8.2f} ms "
                    f"(Embree alone {statistics.median(embree):7.2f} ms, "
                    f"coverage {coverage:.0%})"
                )

    # 2. Texture render and back-projection on fish; first 128 patch cameras of 32^2 (the
    #    completion's), one at a time and together.
    mesh, texture = meshes["fish"]
    caster = RayCaster(mesh)
    patch = sample_local_cameras(mesh, mesh.face_areas, 128, rng, (0.25, 0.25), (0.4, 0.8), 32)
    alone = best_ms(lambda: [render_gbuffer(mesh, c, caster) for c in patch.cameras],
                    args.repeats, clock) / 128
    together = best_ms(lambda: render_gbuffers(mesh, patch.cameras, caster), args.repeats,
                       clock) / 128
    patches = best_ms(lambda: render_patches(mesh, caster, patch.cameras, texture,
                                             features=mesh.vertices), args.repeats, clock) / 128
    results["fish_gbuffer_32_each_ms"] = round(alone, 3)
    results["fish_gbuffer_32_together_ms"] = round(together, 3)
    results["fish_render_patches_32_ms"] = round(patches, 3)
    print(f"fish: 128 patch cameras of 32^2, per camera: one at a time {alone:.3f} ms, "
          f"together (render_gbuffers) {together:.3f} ms; render_patches with the texture and "
          f"per-vertex features {patches:.3f} ms")
    cams = sample_global_cameras(8, rng, fov_y=math.radians(40), resolution=512)
    buffers = [render_gbuffer(mesh, c, caster) for c in cams]
    views = [render_material(gb, texture).albedo for gb in buffers]
    mat_ms = statistics.median(
        best_ms(lambda g=g: render_material(g, texture), args.repeats, clock) for g in buffers
    )
    results["fish_render_material_512_ms"] = round(mat_ms, 3)
    print(f"fish: R_mat 512^2 view {mat_ms:.2f} ms")
    for size in (1024, 2048):
        start = clock()
        raster = rasterize_uv(mesh, size)
        raster_ms = (clock() - start) * 1000.0
        start = clock()
        texels = texel_surface(mesh, raster)
        surface_ms = (clock() - start) * 1000.0
        bp = [
            best_ms(lambda c=c, g=g, v=v, ts=texels: backproject(ts, c, g, v), args.repeats, clock)
            for c, g, v in zip(cams, buffers, views, strict=True)
        ]
        results[f"fish_rasterize_uv_{size}_ms"] = round(raster_ms, 1)
        results[f"fish_texel_surface_{size}_ms"] = round(surface_ms, 1)
        results[f"backproject_{size}_ms"] = round(statistics.median(bp), 2)
        print(
            f"fish: rasterize_uv {size}^2 {raster_ms:.0f} ms, texel_surface {surface_ms:.0f} ms "
            f"({len(texels.index)} texels), backproject 512^2 view -> {size}^2 "
            f"{statistics.median(bp):.1f} ms"
        )
    # 3. Lit renders (pyrender, what previews and turntables show) beside Embree's G-buffer.
    with LitRenderer(mesh, texture) as renderer:
        for size in (256, 512):
            cams = sample_global_cameras(8, rng, fov_y=math.radians(40), resolution=size)
            lit = statistics.median(best_ms(lambda c=c: renderer.render(c), args.repeats, clock)
                                    for c in cams)
            gbuffer = statistics.median(best_ms(
                lambda c=c: render_gbuffer(mesh, c, caster), args.repeats, clock) for c in cams)
            results[f"fish_lit_{size}_ms"] = round(lit, 2)
            results[f"fish_gbuffer_{size}_global_same_cams_ms"] = round(gbuffer, 2)
            print(f"fish: pyrender lit {size}^2 {lit:.1f} ms (Embree G-buffer, same cameras, "
                  f"{gbuffer:.1f} ms)")
    results["clock"] = args.clock
    results["note"] = f"median over 8 cameras of best of {args.repeats} runs; CPUs shared"
    print(json.dumps(results))


if __name__ == "__main__":
    main()
