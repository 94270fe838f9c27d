"""complete: the full texture of a mesh from one test view (paper 4.4, automatic completion).

From the view's back-projected partial texture: a reference brush over its known region, local
cameras over the whole surface chosen greedily (each overlapping completed texture by at least
`min_overlap`, adding the most new texture, no two targets of a batch overlapping), batches of
targets and references through the trained model with synchronised diffusion, predictions
back-projected into still-empty texels, seams dilated and holes filled. For a model trained
with a geometry prior, the targets' holes show the `surface_knn` fill of the partial texture
(`prior: surface`) or the brush's geometry prior the model was trained with (`prior:
geometry`). `passes` such completions, each with its own brush, cameras and noise, are averaged
per texel (closer to the posterior mean, with less detail). Before the passes, `adapt_steps`
fine-tunes a copy of the model on the test view's own patches (`stages.apps.adapt`; off by
default). After them, `shrink` moves the texels not known toward the mean known colour by
how well this mesh's colour is predicted on known texels held out (`stages.apps.shrink`;
`model`: one more pass with a third of the known region's blocks hidden; `surface`: the
`surface_knn` regression's cross-validation; where too little is left for the held-out pass,
nothing is shrunk and coverage.json says why); `continuation` continues the known texture across the
view's edge and `detail` puts back, band by band, the detail the averaging took out
(`stages.apps.finish`). The model may come from another mesh (transfer: wire `model` to
`{from: train.model, mesh: other}`). What each of these gave on the benchmark is in the
README's lever table.

`method: geometry_nn` completes without a model instead: every unseen patch copies the known
patch of nearest geometry (`stages.baselines.geometry_nn`, the evaluation's baseline of that
name), for the meshes where it does better; the `model` input is then not needed.

Outputs: `texture` (albedo.png, alpha.png, coverage.json: texel fractions by known / model /
dilation / hole fill / empty, the shrink weight, the continuation's covariance, the detail's
gains) and `preview` (partial vs completed texture, texel sources, and renders before and
after).
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, field_validator

from pipeline import Context, ExternalPath, Input, Params, Resources, stage


class CompleteParams(Params):
    method: Literal["gloss", "geometry_nn"] = Field(
        "gloss", description="the trained model, or the nearest-geometry patch copy (no model)")
    view: int = Field(0, ge=0, description="index of the view in the split's test list")
    texture_size: int | None = Field(
        None, ge=16, description="output texture side in texels (default: the partial's)"
    )
    patch_size: int | None = Field(
        None, ge=8, description="target and reference patch side in px (default: the model's)"
    )
    brush_patches: int = Field(512, ge=1, description="reference patches sampled from the "
                               "view (the references and the geometry prior's sources)")
    passes: int = Field(4, ge=1, description="completions averaged per texel, each with its "
                        "own brush, cameras and noise (1: one completion; cost grows with it)")
    batch_targets: int = Field(8, ge=1, description="target patches per batch (paper: 8)")
    batch_references: int = Field(8, ge=1, description="reference patches per batch (paper: 8)")
    steps: int | None = Field(None, ge=1, description="sampler steps (default: the model's "
                              "objective's; paper: 20)")
    eta: float = Field(0.0, ge=0.0, le=1.0, description="sampler stochasticity (0: "
                       "deterministic)")
    anchor_known: bool = Field(True, description="hold predictions to the known pixels each "
                               "step (RePaint-style)")
    sync_steps: int | None = Field(None, ge=0, description="first steps fused in UV space "
                                   "(default: the objective's; paper: 8)")
    renoise_steps: int | None = Field(None, ge=1, description="steps after re-noising "
                                      "(default: the objective's; paper: 18)")
    min_overlap: float = Field(
        0.2, ge=0.0, le=1.0, description="least overlap of a camera with completed texture"
    )
    camera_density: float = Field(4.0, gt=0.0, description="candidate views per surface point")
    camera_distance: float = Field(0.25, gt=0.0, description="local camera distance (paper)")
    dilation: int = Field(2, ge=0, description="texel rings of final seam dilation")
    prior: Literal["surface", "geometry"] = Field(
        "surface", description="what the holes of the targets show, for a model trained with a "
        "geometry prior: the surface_knn fill of the known texels (mean colour of the known "
        "texels of nearest curvature and occlusion), or the mean of the brush patches of "
        "nearest geometry (what training shows)")
    colour_correction: Literal["none", "reinhard", "polynomial"] = Field(
        "none", description="correct predicted colours per batch against its known colours "
        "(polynomial needs anchor_known false)")
    vgg_weights: ExternalPath | None = Field(
        None, description="VGG16 safetensors for NNFM on VGG features (default: normal stats)"
    )
    adapt_steps: int = Field(0, ge=0, description="fine-tune a copy of the model this many "
                             "steps on the test view's own patches first (test-time "
                             "adaptation; 0: off)")
    adapt_patches: int = Field(256, ge=1, description="patches of the test view the "
                               "adaptation trains on")
    adapt_lr: float = Field(1e-4, gt=0.0, description="AdamW learning rate of the adaptation")
    shrink: Literal["none", "surface", "model"] = Field(
        "model", description="move the texels not known toward the mean known colour by how "
        "well this mesh's colour is predicted on known texels held out: by the surface_knn "
        "regression (spatial-block cross-validation) or by one more completion pass with one "
        "fold of the known region hidden (stages.apps.shrink)")
    detail: Literal["none", "surface_kriging", "geometry_nn"] = Field(
        "surface_kriging", description="last, add to the texels not known the detail of a donor "
        "texture, band by band, toward the known texels' band energy (stages.apps.detail): "
        "the surface_kriging regression's (it follows the geometry), a geometry_nn copy's (the "
        "known texture's own detail), or none (the averaged completion)")
    detail_scales: list[float] = Field(
        [1.0, 2.0, 4.0, 8.0], min_length=1, description="texels: increasing Gaussian stds, "
        "one detail band each (the finest is what a blur of the first removes)")
    detail_strength: float = Field(
        0.5, ge=0.0, le=1.0, description="share of each band's missing energy the detail puts "
        "back: 0 keeps the averaged completion (best PSNR), 1 the known texels' energy (best "
        "patch statistics)")
    continuation: Literal["none", "kriging"] = Field(
        "kriging", description="add to the texels not known what the surface regression "
        "leaves unexplained on the known texels, kriged into the unseen texels beside them "
        "(stages.baselines.surface_kriging), so the texture goes on across the view's edge")
    device: str = Field("cpu", description="torch device of the model, e.g. 'cuda'")

    @field_validator("detail_scales")
    @classmethod
    def _increasing(cls, scales: list[float]) -> list[float]:
        if min(scales) <= 0 or scales != sorted(set(scales)):
            raise ValueError(f"detail_scales must be increasing positive texels, e.g. "
                             f"[1, 2, 4, 8]; got {scales}")
        return scales


@stage(
    inputs={
        "mesh": "prepare_mesh.mesh",
        "model": Input("train.model", optional=True),
        "partial_textures": "backproject.partial_textures",
        "split": "sample_cameras.split",
        "cameras": "sample_cameras.cameras",
    },
    outputs={"texture": "texture/", "preview": "preview.png"},
    params=CompleteParams,
    resources=Resources(cpus=2),
    warm=True,
)
def complete(ctx: Context[CompleteParams]) -> None:
    """Complete the mesh's texture from one test view's partial texture."""
    import numpy as np
    import torch

    from stages.apps.artifacts import (
        TextureArtifact,
        read_camera,
        read_partial_view,
        split_test_view,
        write_texture_folder,
    )
    from stages.apps.brush import PatchSampling, brush_from_view, view_reference
    from stages.apps.complete import (
        CompletionSettings,
        average_completions,
        batch_progress,
        complete_texture,
        plan_completion,
        resample_partial,
    )
    from stages.apps.coverage import CameraSettings, texel_map
    from stages.apps.finish import finish_completion
    from stages.apps.inpaint import reference_pool
    from stages.apps.previews import completion_preview
    from stages.apps.references import make_descriptor
    from stages.apps.shrink import held_out_weight, shrink_toward_mean
    from stages.apps.sync import sampling_settings
    from stages.baselines.surface import SurfaceData
    from stages.baselines.surface_knn import surface_knn_fill
    from stages.figures import save_png
    from stages.geometry.raycast import RayCaster
    from stages.io.mesh_artifact import load_prepared
    from stages.model.folder import load_denoiser, load_objective

    p = ctx.params
    # 1. The mesh, the test view and its partial texture at the output resolution.
    mesh = load_prepared(ctx.inputs["mesh"]).mesh
    caster = RayCaster(mesh)
    view_id = split_test_view(ctx.inputs["split"], p.view)
    partial = read_partial_view(ctx.inputs["partial_textures"], view_id)
    size = p.texture_size or partial.texture.shape[0]
    texture, alpha = resample_partial(partial.texture, partial.alpha, size)
    ctx.log.info("view %s: %.1f%% of %d^2 texels known", view_id, 100 * alpha.mean(), size)
    if p.method == "geometry_nn":
        _geometry_nn(ctx, mesh, caster, texture, alpha, view_id)
        return

    # 2. The model (kept loaded across meshes) and the settings.
    folder = ctx.inputs["model"]
    if folder is None:
        raise ValueError("method 'gloss' needs the model input: wire model to a train "
                         "instance, or use method: geometry_nn")
    model = ctx.warm(f"denoiser:{folder}:{p.device}", lambda: load_denoiser(folder, p.device))
    objective = load_objective(folder)
    patch = p.patch_size or model.config.patch_size
    camera = read_camera(ctx.inputs["cameras"], view_id)
    reference = view_reference(mesh, caster, camera, texture, alpha)
    if p.adapt_steps and p.shrink == "model":
        raise ValueError("shrink 'model' measures the completion on known texels it hides, "
                         "and adapt_steps trains on those texels first: set adapt_steps: 0 or "
                         "shrink: surface")
    if p.adapt_steps:
        model = _adapt(ctx, model, objective, mesh, caster, partial, reference, patch)
    settings = CompletionSettings(
        cameras=CameraSettings(
            resolution=patch, distance=p.camera_distance, density=p.camera_density
        ),
        diffusion=sampling_settings(objective, p.steps, p.sync_steps, p.renoise_steps, p.eta,
                                    p.anchor_known),
        batch_targets=p.batch_targets,
        batch_references=p.batch_references,
        min_overlap=p.min_overlap,
        dilation=p.dilation,
        colour_correction=p.colour_correction,
    )

    # 3-4. Per pass: a brush over the view's known region (the view itself as global
    # reference), a camera plan, the batches; the passes averaged per texel.
    describe = make_descriptor(p.vgg_weights, p.device)
    texels = texel_map(mesh, size)
    surface = SurfaceData(mesh, texels.raster)
    prior = None
    if p.prior == "surface" and model.config.geometry_prior:
        prior = surface_knn_fill(texture, alpha > 0, surface,
                                 rng=np.random.default_rng(ctx.seed)).astype(np.float32)

    def completion(tex, alp, face_weights, ref, prior_, rng, seed, desc, wanted=None):
        brush = brush_from_view(mesh, caster, tex, alp, face_weights, ref, rng, PatchSampling(
            count=p.brush_patches, resolution=patch, distance=p.camera_distance))
        plan = plan_completion(mesh, caster, texels, alp, rng, settings, wanted)
        ctx.log.info("%s: %d cameras, %d batches (%d targets), %d chosen below the overlap",
                     desc, len(plan.cameras.cameras), len(plan.batches),
                     sum(len(b) for b in plan.batches), plan.relaxed)
        return plan, complete_texture(
            plan, mesh, caster, tex, reference_pool(brush, "albedo", describe, prior_), model,
            objective, torch.Generator().manual_seed(seed), settings, p.device,
            batch_progress(lambda n: ctx.progress(n, f"{desc}: batches")))

    results, batches, relaxed = [], 0, 0
    for i in range(p.passes):
        plan, done = completion(texture, alpha, partial.face_weights, reference, prior, ctx.rng,
                                ctx.seed + i, f"completion pass {i + 1}/{p.passes}")
        results.append(done)
        batches, relaxed = batches + len(plan.batches), relaxed + plan.relaxed
    result = average_completions(results, texels.mapped)
    ctx.log.info("coverage %s; seconds %s", result.coverage, result.seconds)
    weight, skipped = None, None
    if p.shrink == "surface":
        weight = _shrink_weight(ctx, surface, texture, alpha)
    elif p.shrink == "model":
        def held_out(tex, known):  # a pass from the kept texels that completes the hidden ones
            alp, hidden = known.astype(np.float32), (alpha > 0) & ~known
            faces = np.unique(texels.raster.face_id[hidden])
            weights = partial.face_weights.copy()
            weights[faces[faces >= 0]] = 0.0
            prior_ = None if prior is None else surface_knn_fill(
                tex, known, surface, rng=np.random.default_rng(ctx.seed)).astype(np.float32)
            try:
                return completion(tex, alp, weights,
                                  view_reference(mesh, caster, camera, tex, alp), prior_,
                                  np.random.default_rng([ctx.seed, 4]), ctx.seed + p.passes,
                                  "held-out pass", hidden)[1].texture
            except ValueError as error:  # too little left to sample a brush from
                raise _HeldOutFailed(str(error)) from error

        try:
            weight, hidden = held_out_weight(texture, alpha > 0, surface, held_out,
                                             rng=np.random.default_rng([ctx.seed, 3]))
            ctx.log.info("shrink toward the mean known colour: weight %.3f from %d held-out "
                         "texels", weight, hidden.sum())
        except _HeldOutFailed as error:
            skipped = f"the held-out pass could not run, so nothing was shrunk: {error}"
            ctx.log.warning("shrink 'model': %s (shrink: surface measures the weight without "
                            "a pass)", skipped)
    if weight is not None:
        result = result._replace(
            texture=shrink_toward_mean(result.texture, alpha > 0, texels.mapped, weight))
    finished = finish_completion(result.texture, texture, alpha > 0, surface, caster, ctx.seed,
                                 continuation=p.continuation, detail=p.detail,
                                 scales=p.detail_scales, strength=p.detail_strength)
    result = result._replace(texture=finished.texture)
    ctx.log.info("continuation: %s; detail from %s: gains %s", finished.covariance, p.detail,
                 None if finished.gains is None else np.round(finished.gains, 3).tolist())

    # 5. Outputs.
    coverage = {**result.coverage, "view": view_id, "passes": p.passes, "batches": batches,
                "relaxed": relaxed,
                "prior": "none" if not model.config.geometry_prior else p.prior,
                "shrink_weight": weight, "shrink_skipped": skipped,
                "detail_gains": finished.gains,
                "continuation": (None if finished.covariance is None
                                 else finished.covariance._asdict())}
    write_texture_folder(
        ctx.outputs["texture"], TextureArtifact(result.texture, result.alpha, coverage)
    )
    preview = completion_preview(
        mesh, caster, texture, result.texture, result.source, np.random.default_rng(ctx.seed)
    )
    save_png(ctx.outputs["preview"], preview)


class _HeldOutFailed(Exception):
    """The held-out pass of `shrink: model` found too little of the kept region to run."""


def _shrink_weight(ctx, surface, texture, alpha) -> float:
    """`stages.apps.shrink.predictability` of the partial texture, from an rng of its own."""
    import numpy as np

    from stages.apps.shrink import predictability
    from stages.baselines.surface_knn import texel_features
    from stages.views.features import surface_features

    rng = np.random.default_rng([ctx.seed, 2])
    weight = predictability(texture, alpha > 0, surface,
                            texel_features(surface, surface_features(surface.mesh, rng)),
                            rng=rng)
    ctx.log.info("shrink toward the mean known colour: weight %.3f", weight)
    return weight


def _adapt(ctx, model, objective, mesh, caster, partial, reference, patch):
    """The model fine-tuned on the test view's patches (`stages.apps.adapt`), sampled as
    build_patches samples a training view, from an rng of their own (so the completion's draws
    are those of an unadapted run)."""
    import shutil

    import numpy as np

    from stages.apps.adapt import adapt_denoiser
    from stages.baselines.surface import surface_data
    from stages.baselines.surface_knn import texel_features
    from stages.dataset.shards import PatchShards, write_index, write_view_shard
    from stages.dataset.view_patches import PatchSampling, sample_view_patches
    from stages.geometry.uvraster import pad_gutters
    from stages.views.features import conditioning_features, surface_features

    p = ctx.params
    rng = np.random.default_rng([ctx.seed, 1])
    surface = surface_data(mesh, partial.texture.shape[0])
    texture, alpha = pad_gutters(partial.texture, partial.alpha, surface.mapped)
    sample = sample_view_patches(
        mesh, caster, texture, alpha, partial.face_weights, surface,
        texel_features(surface, surface_features(mesh, rng)), conditioning_features(mesh), rng,
        PatchSampling(count=p.adapt_patches, patch_size=patch))
    if sample is None:
        raise ValueError("adapt_steps: no patch of the test view is 30% known; the view sees "
                         "too little of the mesh to adapt on: set adapt_steps: 0")
    folder = ctx.scratch / "adapt_patches"
    shutil.rmtree(folder, ignore_errors=True)
    (folder / "train").mkdir(parents=True)
    count = write_view_shard(folder / "train" / "test.tar", "test", sample.arrays, sample.metas,
                             reference)
    write_index(folder, {"train": [{"view": "test", "shard": "train/test.tar",
                                    "count": count}]}, patch, reference.shape[0])
    progress = ctx.progress(p.adapt_steps, "adaptation steps")
    adapted = adapt_denoiser(model, objective, PatchShards(folder), steps=p.adapt_steps,
                             lr=p.adapt_lr, batch_size=p.batch_targets, seed=ctx.seed,
                             device=p.device,
                             on_step=lambda loss: progress.advance(loss=loss))
    ctx.log.info("adapted %d steps on %d patches of the test view", p.adapt_steps, count)
    return adapted


def _geometry_nn(ctx, mesh, caster, texture, alpha, view_id) -> None:
    """The completion by nearest-geometry patch copy, with the same outputs."""
    import numpy as np

    from stages.apps.artifacts import TextureArtifact, write_texture_folder
    from stages.apps.complete import KNOWN, MODEL, coverage_report
    from stages.apps.previews import completion_preview
    from stages.baselines.geometry_nn import geometry_nn_fill
    from stages.baselines.surface import surface_data
    from stages.figures import save_png

    surface = surface_data(mesh, texture.shape[0])
    known = alpha > 0
    filled = geometry_nn_fill(texture, known, surface, rng=ctx.rng, caster=caster)
    source = np.where(known, KNOWN, MODEL).astype(np.uint8)
    coverage = {**coverage_report(source, surface.mapped), "view": view_id,
                "method": "geometry_nn"}
    write_texture_folder(ctx.outputs["texture"], TextureArtifact(
        filled, np.ones_like(alpha, dtype=np.float32), coverage))
    save_png(ctx.outputs["preview"], completion_preview(
        mesh, caster, texture, filled, source, np.random.default_rng(ctx.seed)))
