"""Train the patch-inpainting model G_M on one mesh's patch shards (paper 3.3-3.4, appendix C).

By default it fine-tunes the shipped base model (`stages/model/base/`, made by `pretrain` over
many generated meshes; the paper fine-tunes a pretrained backbone per mesh); `init: scratch`
trains from random weights. A nanoGPT-style loop: each step draws one view's batch, a colour
transform shared by the batch, per-patch times, training masks and noise from a generator that
is a function of (seed, step) only; the loss to the objective's target covers known pixels
(masks min-pooled to the diffusion resolution), plus an image-space loss near t = 0. The
objective (stages/model/objective.py) is `posterior_flow` by default (a posterior-mean
prediction, then a short flow that adds detail), or `flow` (rectified flow) or `diffusion` (the
paper's v-prediction). Checkpoints go to the run's scratch folder, so a killed `gloss run`
resumes where it stopped and ends with the same weights as an uninterrupted run. Validation runs
on the eval split with raw and EMA weights. Outputs: the EMA model, and a report (loss curves, a
sample grid, metrics). `pretrain` runs the same loop (`fit_model`) over many meshes.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from pipeline import Context, ExternalPath, Input, Params, Resources, stage


class TrainingParams(Params):
    """What `train` and `pretrain` share."""

    # optimisation (paper: AdamW 1e-4, EMA 0.999, batch 8 with attention across the batch)
    steps: int = Field(2000, ge=1, description="optimisation steps")
    batch_size: int = Field(8, ge=1, description="patches per batch, all from one view")
    batch_selection: Literal["random", "geometry"] = Field(
        "random", description="a batch's patches: at random, or an anchor and the patches of "
        "most similar geometry that do not overlap it (as a completion's references)")
    lr: float = Field(1e-4, gt=0, description="AdamW learning rate")
    weight_decay: float = Field(0.01, ge=0, description="AdamW weight decay")
    ema_decay: float = Field(0.999, ge=0, lt=1, description="EMA decay after its warm-up")
    grad_clip: float = Field(1.0, gt=0, description="max global gradient norm")
    image_loss_weight: float = Field(1.0, ge=0, description="weight of the image-space loss")
    image_loss_max_t: int = Field(10, ge=1, description="image loss on patches whose time "
                                  "(x 1000) is below")
    lpips_weights: ExternalPath | None = Field(None, description="LPIPS safetensors (else a "
                                               "structural loss that needs no weights)")
    mask_full: float = Field(0.25, ge=0, description="share of fully hidden training masks")
    mask_irregular: float = Field(0.6, ge=0, description="share of irregular stroke/box masks")
    mask_none: float = Field(0.15, ge=0, description="share of patches with nothing hidden")
    colour_augment: float = Field(0.8, ge=0, le=1, description="share of batches whose colours "
                                  "(every patch and the reference) get one random transform")
    # objective (stages/model/objective.py)
    objective: Literal["posterior_flow", "flow", "diffusion"] = Field(
        "posterior_flow", description="training objective and its sampler")
    mean_share: float = Field(0.5, gt=0, le=1, description="posterior_flow: share of patches "
                              "trained at the posterior-mean stage")
    detail_time: float = Field(0.4, gt=0, lt=1, description="posterior_flow: time the mean is "
                               "re-noised to before the detail flow")
    time_shift: float = Field(1.0, gt=0, description="flow: training and sampling times "
                              "shifted towards noise by this factor")
    # model (ablations: attention per_patch, geometry false)
    backbone: Literal["unet", "sd"] = Field("unet", description="small pixel UNet, or SD 2.1 "
                                            "unCLIP (extra sd, local weights)")
    sd_path: ExternalPath | None = Field(None, description="sd: local SD 2.1 unCLIP folder")
    channels: tuple[int, ...] | None = Field(None, description="unet: width per level "
                                             "(default: the base's; from scratch 32, 64, 96)")
    attention_resolutions: tuple[int, ...] | None = Field(
        None, description="level sides (at the patch size) with attention (default: the "
        "base's levels; from scratch the coarsest)")
    attention: Literal["batch", "per_patch"] = Field("batch", description="batch "
                                                     "multi-attention, or per patch (ablation)")
    attention_group: int = Field(0, ge=0, description="patches per attention group; 0: all")
    retrieval_heads: int | None = Field(None, ge=0, description="unet: heads of the geometry "
                                        "retrieval layer (colours of kept pixels read out by "
                                        "geometry); 0: none; default 4 (unet), 0 (sd)")
    geometry: bool = Field(True, description="condition on normals and positions")
    surface_features: bool | None = Field(None, description="unet: also condition on the "
                                          "surface features of each pixel (convexity fine and "
                                          "coarse, occlusion, up-facing, height); a base without "
                                          "them gets their input weights at zero; default: the "
                                          "base's (from scratch: false)")
    geometry_prior: int = Field(0, ge=0, description="fill the holes the model sees with the "
                                "mean known albedo of this many patches of nearest geometry "
                                "elsewhere (0: the patch's mean kept colour; the shipped bases "
                                "were pretrained with 0)")
    prior: Literal["mixed", "surface", "geometry"] = Field(
        "mixed", description="with geometry_prior > 0, the prior the holes show in training: "
        "the patches' stored surface prior (what complete shows by default), that of "
        "geometry_prior patches of nearest geometry (what fill shows), or either per batch")
    prior_dropout: float = Field(0.0, ge=0, le=1, description="with geometry_prior > 0, share "
                                 "of training batches whose holes show no prior (the patch's "
                                 "mean kept colour), so their colour must come from the batch's "
                                 "other patches and reference through the attention")
    # run
    device: Literal["auto", "cpu", "cuda"] = Field("auto", description="auto: cuda when "
                                                   "available")
    precision: Literal["fp32", "bf16"] = Field("fp32", description="autocast of the forward "
                                               "pass")
    checkpoint_every: int = Field(100, ge=1, description="steps between checkpoints")
    eval_every: int = Field(100, ge=1, description="steps between validations")
    eval_batches: int = Field(4, ge=1, description="eval batches per validation")
    preview_steps: int | None = Field(None, ge=1, description="sampler steps of the sample "
                                      "grid (default: the objective's, as complete uses)")


class TrainParams(TrainingParams):
    init: Literal["base", "scratch"] = Field(
        "base", description="fine-tune the shipped base model of the same geometry and "
        "attention setting (stages/model/base/), or start from random weights")
    base_model: ExternalPath | None = Field(None, description="a model folder to fine-tune "
                                            "instead of the shipped base (e.g. a pretrain "
                                            "output)")
    geometry_prior: int = Field(8, ge=0, description="fill the holes the model sees with the "
                                "mean known albedo of this many patches of nearest geometry "
                                "elsewhere (0: the patch's mean kept colour); none without "
                                "geometry")


@stage(
    inputs={"patch_shards": "build_patches.patch_shards",
            "base": Input("pretrain.model", optional=True)},
    outputs={"model": "model/", "report": "report/"},
    params=TrainParams,
    resources=Resources(cpus=2),
    warm=False,
)
def train(ctx: Context[TrainParams]) -> None:
    from stages.dataset.shards import PatchShards
    from stages.model.folder import shipped_base

    p = ctx.params
    # The base: the wired `base` model (a pretrain or another train output), else base_model,
    # else the shipped base of this geometry / attention setting.
    base = ctx.inputs["base"]
    if base is not None and p.init == "scratch":
        raise ValueError("the base input is wired but init is scratch: set init: base to "
                         "fine-tune it, or unwire it")
    if p.init == "base":
        base = base or p.base_model or shipped_base(p.geometry, p.attention)
        ctx.log.info("fine-tuning %s", base)
    fit_model(ctx, PatchShards(ctx.inputs["patch_shards"]), base)


def fit_model(ctx: Context[TrainingParams], shards, base) -> None:
    """The training loop of `train` and `pretrain`: from `base` (a model folder) or from
    scratch (None), over `shards` (`PatchShards` or `ShardSet`: anything with `batch`, `views`
    and `patch_size`), into the run's `model` and `report` outputs."""
    import time

    import torch

    from stages.model import checkpoint as ckpt
    from stages.model import training as tr
    from stages.model.augment import ColourAugment
    from stages.model.config import ModelConfig
    from stages.model.ema import EMA
    from stages.model.folder import base_identity, fine_tune_config, load_weights, save_denoiser
    from stages.model.masks import MaskMixture
    from stages.model.objective import make_objective

    p = ctx.params
    device = torch.device("cuda" if p.device == "cuda" or (
        p.device == "auto" and torch.cuda.is_available()) else "cpu")
    eval_split = "eval" if shards.views("eval") else "train"
    runtime = {"attention": p.attention, "attention_group": p.attention_group,
               "geometry_prior": p.geometry_prior if p.geometry else 0}
    if base is None:
        channels = p.channels or (32, 64, 96)
        coarsest = (shards.patch_size // 2 ** (len(channels) - 1),)
        config = ModelConfig(backbone=p.backbone, sd_path=str(p.sd_path) if p.sd_path else None,
                             patch_size=shards.patch_size, channels=channels,
                             attention_resolutions=p.attention_resolutions or coarsest,
                             geometry=p.geometry, retrieval_heads=p.retrieval_heads,
                             surface_features=bool(p.surface_features), **runtime)
    else:  # the base's architecture at this patch size; a differing setting is an error
        config = fine_tune_config(base, shards.patch_size, runtime, backbone=p.backbone,
                                  geometry=p.geometry, channels=p.channels,
                                  attention_resolutions=p.attention_resolutions,
                                  retrieval_heads=p.retrieval_heads,
                                  surface_features=p.surface_features)
    settings = tr.TrainSettings(lr=p.lr, weight_decay=p.weight_decay, ema_decay=p.ema_decay,
                             grad_clip=p.grad_clip, image_loss_weight=p.image_loss_weight,
                             image_loss_max_t=p.image_loss_max_t, precision=p.precision,
                             masks=MaskMixture(full=p.mask_full, irregular=p.mask_irregular,
                                               none=p.mask_none),
                             colour=ColourAugment(probability=p.colour_augment))
    objective = make_objective(p.objective, **{
        "diffusion": {}, "flow": {"shift": p.time_shift},
        "posterior_flow": {"mean_share": p.mean_share, "detail_time": p.detail_time},
    }[p.objective])
    image_loss = tr.make_image_loss(p.lpips_weights, device)

    # 1. Model, optimizer, EMA; initial weights from the base, or from the run seed without
    #    touching global RNG.
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(ctx.seed)
        model = tr.build_model(config)
    if base is not None:
        load_weights(model, base, objective)
    model = model.to(device)
    optimizer = tr.make_optimizer(model, settings)
    ema = EMA(model, settings.ema_decay)
    history: dict[str, list] = {"train": [], "val": []}
    start = 0
    # 2. Resume from the newest checkpoint of an interrupted run of this same key.
    if (last := ckpt.latest_checkpoint(ctx.scratch)) is not None:
        info = ckpt.restore_checkpoint(last, model=model, ema=ema, optimizer=optimizer)
        start, history = info.step, info.extra["history"]
        ctx.log.info("resumed from step %d", start)
    eval_set = [shards.batch(eval_split, ctx.seed + 1, i, p.batch_size, p.batch_selection,
                             config.geometry_prior, p.prior, p.prior_dropout).to(device)
                for i in range(p.eval_batches)]

    # 3. The loop.
    progress = ctx.progress(p.steps, "steps", done=start)
    tick = time.monotonic()
    for step in range(start, p.steps):
        generator = tr.step_generator(ctx.seed, step)
        batch = shards.batch("train", ctx.seed, step, p.batch_size, p.batch_selection,
                             config.geometry_prior, p.prior, p.prior_dropout).to(device)
        logs = tr.training_step(model, optimizer, ema, batch, objective, generator, settings,
                             image_loss)
        history["train"].append([step + 1, logs["loss"], logs["target_loss"],
                                 logs["image_loss"]])
        if (step + 1) % p.eval_every == 0 or step + 1 == p.steps:
            raw = tr.validate(model, eval_set, objective, settings, image_loss)
            with ema.applied(model):
                averaged = tr.validate(model, eval_set, objective, settings, image_loss)
            history["val"].append([step + 1, raw["loss"], averaged["loss"]])
            ctx.log.info("step %d: val loss raw %.4f ema %.4f", step + 1, raw["loss"],
                         averaged["loss"])
        if (step + 1) % p.checkpoint_every == 0 and step + 1 < p.steps:
            ckpt.save_checkpoint(ctx.scratch, model=model, ema=ema, optimizer=optimizer,
                            config=config, step=step + 1, seed=ctx.seed,
                            extra={"history": history})
        now = time.monotonic()
        progress.advance(loss=logs["loss"], steps_per_s=1.0 / max(now - tick, 1e-9))
        tick = now

    # 4. The EMA model and the report.
    ema.copy_to(model)
    final = history["val"][-1]
    info = {"steps": p.steps, "seed": ctx.seed, "batch_size": p.batch_size,
            "val_loss_raw": final[1], "val_loss_ema": final[2], "eval_split": eval_split,
            **base_identity(base),
            "prior": p.prior if config.geometry_prior else "none",
            "prior_dropout": p.prior_dropout if config.geometry_prior else 0.0}
    save_denoiser(ctx.outputs["model"], model, objective, training=info)
    _report(ctx.outputs["report"], model, shards, eval_split, objective, settings, history,
            info, ctx.seed, p, device)


def _report(folder, model, shards, eval_split, objective, settings, history, info, seed, p,
            device):
    """Loss curves, a sample grid (input, mask, prediction, truth) and metrics.json."""
    import numpy as np

    from stages.figures import contact_sheet, loss_plot, save_png
    from stages.io.artifacts import write_json
    from stages.model.training import preview, step_generator

    train = np.array(history["train"])
    val = np.array(history["val"])
    loss_plot(folder / "loss_curve.png", {
        "train loss": (train[:, 0], train[:, 1]), "val loss (raw)": (val[:, 0], val[:, 1]),
        "val loss (EMA)": (val[:, 0], val[:, 2])}, title="training", xlabel="step",
        ylabel="loss")
    batch = shards.batch(eval_split, seed + 2, 0, min(p.batch_size, 8), p.batch_selection,
                         model.config.geometry_prior, p.prior, p.prior_dropout).to(device)
    rows = preview(model, batch, objective, step_generator(seed, -1), settings,
                   steps=p.preview_steps or objective.sampling_defaults[0])
    tiles, labels = [], []
    for name in ("given", "keep", "prediction", "truth"):
        for image in getattr(rows, name).cpu().numpy().transpose(0, 2, 3, 1):
            tiles.append(image)
            labels.append(name)
    save_png(folder / "samples.png", contact_sheet(tiles, labels=labels,
                                                   cols=batch.batch_size, tile=96))
    write_json(folder / "metrics.json", {**info, "final_train_loss": float(train[-10:, 1].mean())})
