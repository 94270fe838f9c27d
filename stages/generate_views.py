"""Generate single views of the mesh that follow its geometry (paper 3.2, step B).

Backends:
- `procedural` (default, no weights): each view's appearance is drawn from its prompt's seed and
  defined over the whole surface from local geometry (convexity, occlusion, orientation, height)
  and 3D noise; it is baked into a full ground-truth texture and rendered lit (random ambient,
  key/fill lights, SH environment, optional specular) over a background. Ground truth is known
  everywhere, which the evaluation uses.
- `folder`: views made elsewhere (e.g. ComfyUI from render_controls' images), `<view id>.png`
  (or .jpg/.exr) per camera, validated.
- `diffusers` (extra `sd`): SD 1.5 with normal, depth and canny ControlNets (strengths
  1.0 / 0.7 / 0.5) from local folders; nothing is downloaded.
Views whose quality score (coverage, contrast, sharpness) is below `min_quality` are dropped.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from pipeline import Context, ExternalPath, Params, stage


class GenerateViewsParams(Params):
    backend: Literal["procedural", "folder", "diffusers"] = Field(
        "procedural", description="view generator (see the module docstring)")
    min_quality: float = Field(0.2, ge=0.0, le=1.0, description="drop views scoring below")
    # procedural
    specular_probability: float = Field(0.0, ge=0.0, le=1.0, description="procedural: share "
                                        "of views with a specular term (the SH de-lighter "
                                        "assumes matte surfaces)")
    supersample: int = Field(3, ge=1, le=5, description="procedural: rays per pixel side (odd)")
    # folder
    folder: ExternalPath | None = Field(None, description="folder: the views, <view id>.png")
    # diffusers
    base_model: ExternalPath | None = Field(None, description="diffusers: SD 1.5 folder")
    normal_controlnet: ExternalPath | None = Field(None, description="diffusers: normal "
                                                   "ControlNet folder")
    depth_controlnet: ExternalPath | None = Field(None, description="diffusers: depth "
                                                  "ControlNet folder")
    canny_controlnet: ExternalPath | None = Field(None, description="diffusers: canny "
                                                  "ControlNet folder")
    steps: int = Field(30, ge=1, description="diffusers: sampler steps")
    guidance_scale: float = Field(7.5, ge=0.0, description="diffusers: classifier-free guidance")
    device: str = Field("cpu", description="diffusers: torch device")
    dtype: Literal["float32", "float16", "bfloat16"] = Field(
        "float32", description="diffusers: weights precision (half needs a GPU)")


@stage(
    inputs={"mesh": "prepare_mesh.mesh", "cameras": "sample_cameras.cameras",
            "controls": "render_controls.controls", "prompts": "prompts.prompts"},
    outputs={"views": "views/", "ground_truth": "ground_truth/",
             "contact_sheet": "contact_sheet.png"},
    params=GenerateViewsParams,
    warm=True,
)
def generate_views(ctx: Context[GenerateViewsParams]) -> None:

    from stages.figures import contact_sheet, save_png
    from stages.io.artifacts import read_cameras, read_json, write_json
    from stages.io.images import read_image, write_png
    from stages.io.mesh_artifact import load_prepared
    from stages.views.quality import view_quality

    p = ctx.params
    prepared = load_prepared(ctx.inputs["mesh"])
    cameras = read_cameras(ctx.inputs["cameras"])
    prompts = read_json(ctx.inputs["prompts"])["prompts"]
    controls = ctx.inputs["controls"]
    ids = list(cameras)
    masks = {i: read_image(controls / i / "mask.png", srgb=False)[..., 0] > 0.5 for i in ids}

    # 1. The views, by backend (procedural also yields ground-truth albedo images and textures).
    if p.backend == "procedural":
        images, albedos, records = _procedural(ctx, prepared, cameras, prompts)
    elif p.backend == "folder":
        images, albedos, records = _folder(p, cameras), None, {}
    else:
        images, albedos, records = _diffusers(ctx, cameras, prompts, controls), None, {}

    # 2. Score every view; keep those good enough.
    scores, kept, tiles = {}, [], []
    for k, view in enumerate(ids):
        q = view_quality(images[k], masks[view])
        scores[view] = {"score": q.score, "coverage": q.coverage, "contrast": q.contrast,
                        "sharpness": q.sharpness}
        out = ctx.outputs["views"] / view
        out.mkdir()
        write_png(out / "image.png", images[k])
        if albedos is not None:
            write_png(out / "albedo.png", albedos[k])
        write_json(out / "view.json", {"prompt": prompts[k % len(prompts)],
                                       "quality": scores[view], **records.get(view, {})})
        if q.score >= p.min_quality:
            kept.append(view)
        tiles.append(images[k])
    if not kept:
        raise RuntimeError(f"every view scored below min_quality={p.min_quality} (best "
                           f"{max(s['score'] for s in scores.values()):.3f}): lower min_quality "
                           "or check the views")
    write_json(ctx.outputs["views"] / "index.json", {
        "views": kept, "dropped": [v for v in ids if v not in kept], "scores": scores,
        "backend": p.backend, "ground_truth": albedos is not None})
    labels = [f"{v} {scores[v]['score']:.2f}" + ("" if v in kept else " X") for v in ids]
    save_png(ctx.outputs["contact_sheet"], contact_sheet(tiles, labels=labels))
    ctx.log.info("kept %d of %d views", len(kept), len(ids))


def _procedural(ctx, prepared, cameras, prompts):
    """Bake each view's appearance into its ground-truth texture and render it lit."""
    import numpy as np

    from stages.geometry.raycast import RayCaster
    from stages.geometry.uvraster import rasterize_uv
    from stages.io.artifacts import write_json
    from stages.io.images import write_png
    from stages.views.features import surface_features
    from stages.views.procedural import appearance_from_prompt, draw_lighting
    from stages.views.render import bake_appearance, render_lit_view

    mesh = prepared.mesh
    size = prepared.texture_size
    features = surface_features(mesh, ctx.rng).as_matrix()
    raster = rasterize_uv(mesh, size)
    caster = RayCaster(mesh)
    images, albedos, records = [], [], {}
    progress = ctx.progress(len(cameras), "views")
    for k, (view, camera) in enumerate(cameras.items()):
        prompt = prompts[k % len(prompts)]
        appearance = appearance_from_prompt(prompt, base_seed=ctx.seed)
        texture = bake_appearance(mesh, raster, features, appearance)
        toward = np.asarray(camera.position) / np.linalg.norm(camera.position)
        lighting = draw_lighting(ctx.rng, toward=toward,
                                 specular_probability=ctx.params.specular_probability)
        background = ctx.rng.uniform(0.2, 0.6) * np.ones(3, np.float32)
        lit = render_lit_view(mesh, caster, camera, texture, lighting, background,
                              ctx.params.supersample)
        images.append(lit.image)
        albedos.append(lit.albedo)
        out = ctx.outputs["ground_truth"] / view
        out.mkdir()
        write_png(out / "texture.png", texture, bits=16)
        records[view] = {"appearance": appearance.as_dict(), "lighting": lighting.as_dict(),
                         "background": background.tolist()}
        write_json(out / "appearance.json", records[view]["appearance"])
        progress.advance()
    return np.stack(images), np.stack(albedos), records


def _folder(p, cameras):
    from stages.views.folder import load_folder_views

    first = next(iter(cameras.values()))
    return load_folder_views(p.folder, list(cameras), first.height, first.width)


def _diffusers(ctx, cameras, prompts, controls):
    import numpy as np
    import torch

    from stages.io.images import read_image
    from stages.views.diffusers_backend import generate_sd_views, load_controlnet_pipeline

    p = ctx.params
    paths = (p.base_model, p.normal_controlnet, p.depth_controlnet, p.canny_controlnet)
    if any(x is None for x in paths):
        raise ValueError("the diffusers backend needs base_model, normal_controlnet, "
                         "depth_controlnet and canny_controlnet: local diffusers folders")
    pipe = ctx.warm(f"sd-controlnet:{':'.join(map(str, paths))}:{p.device}:{p.dtype}",
                    lambda: load_controlnet_pipeline(*paths, device=p.device, dtype=p.dtype))
    ids = list(cameras)
    load = lambda name, i: read_image(controls / i / name, srgb=False)  # noqa: E731
    normals = np.stack([load("normal.png", i)[..., :3] for i in ids])
    depth = np.stack([load("depth.png", i)[..., 0] for i in ids])
    canny = np.stack([load("canny.png", i)[..., 0] for i in ids])
    view_prompts = [prompts[k % len(prompts)] for k in range(len(ids))]
    generator = torch.Generator().manual_seed(ctx.seed)
    return generate_sd_views(pipe, view_prompts, normals, depth, canny, generator,
                             steps=p.steps, guidance_scale=p.guidance_scale)
