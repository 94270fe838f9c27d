"""Seconds per automatic completion and per fill of ~10% of fish, with the default model.

The default model is the default `ModelConfig` UNet, randomly initialised (timing does not
depend on the weights). The partial texture is fish's own texture back-projected from one global
view (512 px); the brush is that view's (64 patches). Completion and fill use the paper's
settings (64 px patches, 8 targets + 8 references, 20 steps, 8 synchronised, re-noise 18). The
fill regenerates the faces nearest one point, about 10% of the surface area, of the completed
texture. Phases: camera selection (candidates, projections, greedy batches), render (targets,
reference selection), diffusion (model calls), sync (UV fusion of the synchronised steps),
back-projection and seal (dilation and hole fill). The last line is one JSON object.

    python bench/complete.py [--meshes ../shared/meshes] [--texture-size 1024] [--threads 2]
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from stages.apps.brush import PatchSampling, brush_from_view, view_reference
from stages.apps.complete import CompletionSettings, complete_texture, plan_completion
from stages.apps.coverage import texel_map
from stages.apps.fill import FillSettings, fill_texture, plan_fill, selection_from_faces
from stages.apps.inpaint import reference_pool
from stages.geometry.backproject import backproject
from stages.geometry.prepare import prepare_mesh
from stages.geometry.raycast import RayCaster, render_gbuffer
from stages.geometry.sampling import (
    face_sampling_weights,
    sample_global_cameras,
    visible_pixel_counts,
)
from stages.geometry.texture import render_material
from stages.io.mesh_files import load_mesh_file
from stages.model.config import ModelConfig
from stages.model.objective import make_objective
from stages.model.training import build_model

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--meshes", type=Path, default=REPO.parent / "shared" / "meshes")
    ap.add_argument("--texture-size", type=int, default=1024)
    ap.add_argument("--fill-fraction", type=float, default=0.1)
    ap.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    t = args.texture_size

    # 1. Fish, one view of its texture back-projected, the view's brush, the default model.
    prepared = prepare_mesh(load_mesh_file(args.meshes / "fish" / "fish.obj"), texture_size=t)
    mesh = prepared.mesh
    caster = RayCaster(mesh)
    rng = np.random.default_rng(0)
    camera = sample_global_cameras(1, rng, resolution=512)[0]
    g = render_gbuffer(mesh, camera, caster)
    texels = texel_map(mesh, t)
    truth = prepared.texture
    view = backproject(texels.surface, camera, g, render_material(g, truth).albedo)
    weights = face_sampling_weights(
        mesh.face_areas, visible_pixel_counts(g.face_id, len(mesh.faces))
    )
    brush = brush_from_view(
        mesh,
        caster,
        view.texture,
        view.alpha,
        weights,
        view_reference(mesh, caster, camera, view.texture, view.alpha),
        rng,
        PatchSampling(),
    )
    pool = reference_pool(brush)
    torch.manual_seed(0)
    model = build_model(ModelConfig()).to(args.device).eval()
    objective = make_objective("posterior_flow")
    print(
        f"fish: {len(mesh.faces)} faces, {t}^2 texture, {texels.mapped.sum()} mapped texels, "
        f"{100 * view.alpha[texels.mapped].mean():.1f}% known; brush {brush.count} patches"
    )

    # 2. Automatic completion.
    settings = CompletionSettings()
    start = time.perf_counter()
    plan = plan_completion(mesh, caster, texels, view.alpha, rng, settings)
    selection_s = time.perf_counter() - start
    targets = sum(len(b) for b in plan.batches)
    print(
        f"completion: {len(plan.cameras.cameras)} cameras, {len(plan.batches)} batches, "
        f"{targets} targets; camera selection {selection_s:.1f} s"
    )
    result = complete_texture(
        plan,
        mesh,
        caster,
        view.texture,
        pool,
        model,
        objective,
        torch.Generator().manual_seed(0),
        settings,
        args.device,
        lambda done, total: print(f"  batch {done}/{total}", flush=True),
    )
    complete_phases = {"camera_selection": selection_s, **result.seconds}
    complete_s = sum(complete_phases.values())
    print(f"completion: {complete_s:.1f} s {_fmt(complete_phases)}; coverage {result.coverage}")

    # 3. Fill ~10% of the surface (the faces nearest one point) of the completed texture.
    centres = mesh.triangles.mean(axis=1)
    order = np.argsort(np.linalg.norm(centres - centres[len(centres) // 3], axis=1))
    area = np.cumsum(mesh.face_areas[order])
    faces = order[: int(np.searchsorted(area, args.fill_fraction * area[-1])) + 1]
    fill_settings = FillSettings()
    start = time.perf_counter()
    fill_plan = plan_fill(
        mesh, caster, texels, selection_from_faces(texels, faces), rng, fill_settings
    )
    fill_selection_s = time.perf_counter() - start
    filled = fill_texture(
        fill_plan,
        mesh,
        caster,
        result.texture,
        result.alpha,
        pool,
        model,
        objective,
        torch.Generator().manual_seed(1),
        fill_settings,
        args.device,
    )
    fill_phases = {"camera_selection": fill_selection_s, **filled.seconds}
    fill_s = sum(fill_phases.values())
    print(
        f"fill of {len(faces)} faces ({100 * args.fill_fraction:.0f}% of the area): "
        f"{len(fill_plan.batches)} batches, {sum(len(b) for b in fill_plan.batches)} targets; "
        f"{fill_s:.1f} s {_fmt(fill_phases)}"
    )

    print(
        json.dumps(
            {
                "complete_fish_s": round(complete_s, 2),
                "fill_fish_s": round(fill_s, 2),
                "complete_phases_s": {k: round(v, 2) for k, v in complete_phases.items()},
                "fill_phases_s": {k: round(v, 2) for k, v in fill_phases.items()},
                "complete_batches": len(plan.batches),
                "complete_targets": targets,
                "fill_batches": len(fill_plan.batches),
                "texture_size": t,
                "coverage": result.coverage,
                "device": args.device,
                "threads": args.threads,
                "cpu": platform.processor() or platform.machine(),
            }
        )
    )


def _fmt(phases: dict[str, float]) -> str:
    return "(" + ", ".join(f"{k} {v:.1f}" for k, v in phases.items()) + ")"


if __name__ == "__main__":
    main()
