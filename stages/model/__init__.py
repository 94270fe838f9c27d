"""The GLOSS patch-inpainting model `G_M` (paper 3.3-3.4, appendices B-C), in plain torch.

Modules, one concept each (import them directly; this package imports nothing, so that stage
modules can name it without loading torch):
    config      ModelConfig: architecture, ablation switches, to/from dict
    batch       PatchBatch (the data contract), Conditions, model space x = 2 rho - 1
    denoiser    the backbone interface (encode, encode_conditions, forward, decode)
    attention   batch multi-attention over all patches of a batch (or subgroups, or per patch)
    retrieval   geometry retrieval: kept colours read out by geometry, per cell and per patch
    unet        the default small pixel-space UNet
    sd_backbone SD 2.1 unCLIP UNet with extra input channels and batch attention (extra `sd`)
    objective   the objective interface; diffusion, flow, posterior_flow one module each
    schedule    scaled-linear DDPM schedule and its zero-terminal-SNR rescaling
    sampler     one sampler for every objective, synchronised-diffusion and re-noise hooks
    augment     per-batch colour transforms (in-context training)
    losses      masked target loss, min-pooling, structural image-space loss
    vgg, lpips  VGG16 features and LPIPS from local safetensors weights
    masks       full / irregular (LaMa-style) / no training masks
    ema         weight averaging with warm-up
    training    build_model, make_optimizer, step_generator, training_step, validate, preview
    checkpoint  resumable checkpoints (safetensors + JSON)
    folder      the model folder (weights, config, objective), the shipped base models
"""
