"""fill: regenerate selected faces of a texture with a reference brush (paper 4.2).

The selection is a face list file (`faces`) or a UV-space mask image (`uv_mask`). Local cameras
cover the selected faces (extra closer cameras where they miss small or occluded faces); targets
and brush references go through the model in one batch, with synchronised diffusion; the
predictions are back-projected into the selection and blended with the texture already there
over `blend_margin` texels. Every texel outside the selection and its margin stays bit-identical.
With `channel: material` the packed (metallic, roughness, 0) texture is filled from a material
brush instead of the albedo. The model may come from another mesh (transfer).

Outputs: `texture`, `preview.png` (maps and lit renders before and after) and
`before_after.mp4` (the mesh before and after, lit and turning side by side).

Each fill is an artifact: wire `texture` to the previous fill (or completion) to chain fills;
history and undo are the store's runs (`gloss lineage`, `gloss fill` pins its runs).
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from pipeline import Context, ExternalPath, Input, Params, Resources, stage


class FillParams(Params):
    faces: ExternalPath | None = Field(
        None, description="text file of face indices to fill (whitespace or comma separated)"
    )
    uv_mask: ExternalPath | None = Field(
        None, description="UV-space mask image, white = fill (instead of faces)"
    )
    channel: Literal["albedo", "material"] = Field(
        "albedo", description="fill the albedo, or the packed material with a material brush"
    )
    texture_size: int | None = Field(
        None, ge=16, description="texture side without a current texture (default: the mesh's)"
    )
    blend_margin: int = Field(4, ge=0, description="texels around the selection blended")
    turntable_frames: int = Field(24, ge=1, le=240, description="frames of before_after.mp4 "
                                  "(the texture before and after, lit, turning side by side)")
    batch_targets: int = Field(8, ge=1, description="target patches per batch")
    batch_references: int = Field(8, ge=1, description="reference patches per batch")
    steps: int | None = Field(None, ge=1, description="sampler steps (default: the model's "
                              "objective's; paper: 20)")
    eta: float = Field(0.0, ge=0.0, le=1.0, description="sampler stochasticity (0: "
                       "deterministic)")
    anchor_known: bool = Field(False, description="hold predictions to the kept context each "
                               "step (off: the margin blends the model's own output)")
    sync_steps: int | None = Field(None, ge=0, description="first steps fused in UV space "
                                   "(default: the objective's; paper: 8)")
    renoise_steps: int | None = Field(None, ge=1, description="steps after re-noising "
                                      "(default: the objective's; paper: 18)")
    camera_density: float = Field(4.0, gt=0.0, description="candidate views per surface point")
    camera_distance: float = Field(0.25, gt=0.0, description="local camera distance (paper)")
    dilation: int = Field(2, ge=0, description="texel rings of dilation inside the selection")
    colour_correction: Literal["none", "reinhard", "polynomial"] = Field(
        "none", description="correct predicted colours per batch against its known colours "
        "(polynomial needs anchor_known false)")
    vgg_weights: ExternalPath | None = Field(
        None, description="VGG16 safetensors for NNFM on VGG features (default: normal stats)"
    )
    device: str = Field("cpu", description="torch device of the model, e.g. 'cuda'")

    @model_validator(mode="after")
    def _one_selection(self) -> FillParams:
        if (self.faces is None) == (self.uv_mask is None):
            raise ValueError("give exactly one of faces (a face list file) or uv_mask (an image)")
        return self


@stage(
    inputs={
        "mesh": "prepare_mesh.mesh",
        "model": "train.model",
        "brush": "make_brush.brush",
        "texture": Input("complete.texture", optional=True),
    },
    outputs={"texture": "texture/", "preview": "preview.png", "before_after": "before_after.mp4"},
    params=FillParams,
    resources=Resources(cpus=2),
    warm=True,
)
def fill(ctx: Context[FillParams]) -> None:
    """Fill the selected faces of the current texture (or of an empty one) with the brush."""
    import numpy as np
    import torch

    from stages.apps.artifacts import (
        TextureArtifact,
        read_faces,
        read_texture_folder,
        write_texture_folder,
    )
    from stages.apps.brush import load_brush
    from stages.apps.complete import batch_progress
    from stages.apps.coverage import CameraSettings, texel_map
    from stages.apps.fill import (
        FillSettings,
        fill_texture,
        plan_fill,
        selection_from_faces,
        selection_from_mask,
    )
    from stages.apps.inpaint import reference_pool
    from stages.apps.previews import fill_preview
    from stages.apps.references import make_descriptor
    from stages.apps.sync import sampling_settings
    from stages.figures import save_mp4, save_png
    from stages.geometry.lit import turntable_pair
    from stages.geometry.raycast import RayCaster
    from stages.io.images import read_image
    from stages.io.mesh_artifact import load_prepared
    from stages.model.folder import load_denoiser, load_objective

    p = ctx.params
    # 1. Mesh, brush and the current texture (empty when there is none).
    prepared = load_prepared(ctx.inputs["mesh"])
    mesh, caster = prepared.mesh, RayCaster(prepared.mesh)
    brush = load_brush(ctx.inputs["brush"])
    current = None if ctx.inputs["texture"] is None else read_texture_folder(ctx.inputs["texture"])
    size = current.albedo.shape[0] if current else p.texture_size or prepared.texture_size
    nothing = np.zeros((size, size), np.float32)
    albedo = np.zeros((size, size, 3), np.float32) if current is None else current.albedo
    albedo_alpha = nothing if current is None else current.alpha
    material = None if current is None else current.material
    if p.channel == "albedo":
        texture, alpha = albedo, albedo_alpha
    elif material is None:  # a first material fill starts from nothing known
        texture, alpha = np.zeros_like(albedo), nothing
    else:  # the material shares the albedo's alpha
        texture, alpha = material, albedo_alpha

    # 2. The selection.
    texels = texel_map(mesh, size)
    if p.faces is not None:
        selection = selection_from_faces(texels, read_faces(p.faces))
    else:
        selection = selection_from_mask(texels, read_image(p.uv_mask, srgb=False))
    ctx.log.info("%d texels selected of %d^2", int(selection.sum()), size)

    # 3. Model, settings, plan and run.
    folder = ctx.inputs["model"]
    model = ctx.warm(f"denoiser:{folder}:{p.device}", lambda: load_denoiser(folder, p.device))
    objective = load_objective(folder)
    settings = FillSettings(
        cameras=CameraSettings(
            resolution=brush.resolution, distance=p.camera_distance, density=p.camera_density
        ),
        diffusion=sampling_settings(objective, p.steps, p.sync_steps, p.renoise_steps, p.eta,
                                    p.anchor_known),
        batch_targets=p.batch_targets,
        batch_references=p.batch_references,
        blend_margin=p.blend_margin,
        dilation=p.dilation,
        colour_correction=p.colour_correction,
    )
    plan = plan_fill(mesh, caster, texels, selection, ctx.rng, settings)
    ctx.log.info("%d cameras, %d batches", len(plan.cameras.cameras), len(plan.batches))
    result = fill_texture(
        plan,
        mesh,
        caster,
        texture,
        alpha,
        reference_pool(brush, p.channel, make_descriptor(p.vgg_weights, p.device)),
        model,
        objective,
        torch.Generator().manual_seed(ctx.seed),
        settings,
        p.device,
        batch_progress(lambda n: ctx.progress(n, "fill batches")),
    )
    ctx.log.info("coverage %s; seconds %s", result.coverage, result.seconds)

    # 4. Outputs: the other channel passes through unchanged (alpha.png is the albedo's).
    coverage = {**result.coverage, "channel": p.channel, "batches": len(plan.batches)}
    if p.channel == "albedo":
        out = TextureArtifact(result.texture, result.alpha, coverage, material)
    else:
        out = TextureArtifact(albedo, albedo_alpha, coverage, result.texture)
    write_texture_folder(ctx.outputs["texture"], out)
    preview = fill_preview(
        mesh,
        caster,
        texture,
        result.texture,
        selection,
        texels.raster,
        np.random.default_rng(ctx.seed),
        albedo=None if p.channel == "albedo" else albedo,
    )
    save_png(ctx.outputs["preview"], preview)
    save_mp4(ctx.outputs["before_after"], turntable_pair(
        mesh, (albedo, material), (out.albedo, out.material), frames=p.turntable_frames))
