"""Diffusers backend of generate_views (extra `sd`): Stable Diffusion 1.5 with normal, depth and
canny ControlNets (paper section 3.2), loaded from local folders only, never downloading.

Models are diffusers folders (`save_pretrained` layout): the base model (unet, vae, text_encoder,
tokenizer, scheduler) and one ControlNet each for normals, depth and canny edges, e.g. local
copies of SD 1.5 and lllyasviel/control_v11p_sd15_normalbae, control_v11f1p_sd15_depth and
control_v11p_sd15_canny. The safety checker is not loaded.

Control images, as those ControlNets were trained:
- normals : (n, H, W, 3) in [0, 1], camera-frame normals encoded as (n + 1) / 2
- depth   : (n, H, W) in [0, 1], near bright, far and background dark
- canny   : (n, H, W) in {0, 1}, white edges on black
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from stages.io.images import srgb_to_linear

if TYPE_CHECKING:
    import torch
    from diffusers import StableDiffusionControlNetPipeline

# The paper's ControlNet conditioning scales, in pipeline order.
CONTROLS = ("normal", "depth", "canny")
CONDITIONING_SCALES = (1.0, 0.7, 0.5)
NEGATIVE_PROMPT = "blurry, low quality, text, watermark, cropped, deformed"


def load_controlnet_pipeline(
    base_model: Path,
    normal_controlnet: Path,
    depth_controlnet: Path,
    canny_controlnet: Path,
    *,
    device: str = "cpu",
    dtype: str = "float32",
) -> StableDiffusionControlNetPipeline:
    """Load SD 1.5 + the three ControlNets from local diffusers folders (`local_files_only`).

    base_model        : folder with model_index.json (unet, vae, text_encoder, tokenizer,
                        scheduler)
    *_controlnet      : folders with a ControlNetModel each
    device            : torch device, e.g. "cpu", "cuda"
    dtype             : "float32", "float16" or "bfloat16" (half precision needs a GPU)
    returns a StableDiffusionControlNetPipeline with a MultiControlNetModel in CONTROLS order
    """
    torch, diffusers = _import_diffusers()
    dtypes = {"float32": torch.float32, "float16": torch.float16, "bfloat16": torch.bfloat16}
    if dtype not in dtypes:
        raise ValueError(f"dtype must be one of {sorted(dtypes)}, got {dtype!r}")
    paths = {"base_model": Path(base_model)} | {
        f"{name}_controlnet": Path(p)
        for name, p in zip(
            CONTROLS, (normal_controlnet, depth_controlnet, canny_controlnet), strict=True
        )
    }
    missing = [f"{key}={path}" for key, path in paths.items() if not path.is_dir()]
    if missing:
        raise FileNotFoundError(
            f"model folders not found: {', '.join(missing)}; pass local diffusers folders "
            f"(save_pretrained layout), nothing is downloaded"
        )
    controlnets = [
        diffusers.ControlNetModel.from_pretrained(
            paths[f"{name}_controlnet"], dtype=dtypes[dtype], local_files_only=True
        )
        for name in CONTROLS
    ]
    pipeline = diffusers.StableDiffusionControlNetPipeline.from_pretrained(
        paths["base_model"],
        controlnet=diffusers.MultiControlNetModel(controlnets),
        safety_checker=None,
        feature_extractor=None,
        requires_safety_checker=False,
        dtype=dtypes[dtype],
        local_files_only=True,
    )
    pipeline.set_progress_bar_config(disable=True)
    return pipeline.to(device)


def generate_sd_views(
    pipeline: StableDiffusionControlNetPipeline,
    prompts: Sequence[str],
    normals: np.ndarray,
    depth: np.ndarray,
    canny: np.ndarray,
    generator: torch.Generator,
    *,
    steps: int = 30,
    guidance_scale: float = 7.5,
    negative_prompt: str = NEGATIVE_PROMPT,
    conditioning_scales: tuple[float, float, float] = CONDITIONING_SCALES,
    batch_size: int = 4,
) -> np.ndarray:
    """Generate one view per prompt and set of control images.

    pipeline  : from `load_controlnet_pipeline`
    prompts   : n prompts, one per view
    normals   : (n, H, W, 3) float in [0, 1], (normal + 1) / 2 in the camera frame
    depth     : (n, H, W) float in [0, 1], near bright
    canny     : (n, H, W) float in {0, 1}, edges white
    generator : draws one seed per view up front, so a view does not depend on `batch_size`
    steps, guidance_scale, negative_prompt : sampler settings
    conditioning_scales : (normal, depth, canny); the paper's 1.0 / 0.7 / 0.5
    returns (n, H, W, 3) float32 linear RGB in [0, 1]; H and W must be multiples of 8 times the
            VAE's downsampling (8 for SD 1.5)
    """
    torch, _ = _import_diffusers()
    normals = np.asarray(normals, dtype=np.float32)
    depth = np.asarray(depth, dtype=np.float32)
    canny = np.asarray(canny, dtype=np.float32)
    n = len(prompts)
    if normals.ndim != 4 or normals.shape[0] != n or normals.shape[3] != 3:
        raise ValueError(f"normals must be (n, H, W, 3) with n = {n} prompts, got {normals.shape}")
    size = normals.shape[1:3]
    for name, image in (("depth", depth), ("canny", canny)):
        if image.shape != (n, *size):
            raise ValueError(f"{name} must be (n, H, W) = {(n, *size)}, got {image.shape}")
    factor = pipeline.vae_scale_factor
    if size[0] % factor or size[1] % factor:
        raise ValueError(f"views must be multiples of {factor} pixels, got {size[1]}x{size[0]}")

    seeds = torch.randint(0, 2**62, (n,), generator=generator).tolist()
    views = np.zeros((n, *size, 3), dtype=np.float32)
    for start in range(0, n, batch_size):
        batch = slice(start, min(start + batch_size, n))
        controls = [
            _tensor(normals[batch]),
            _tensor(np.repeat(depth[batch, ..., None], 3, axis=3)),
            _tensor(np.repeat(canny[batch, ..., None], 3, axis=3)),
        ]
        result = pipeline(
            prompt=list(prompts[batch]),
            negative_prompt=[negative_prompt] * len(controls[0]),
            image=controls,
            height=size[0],
            width=size[1],
            num_inference_steps=steps,
            guidance_scale=guidance_scale,
            controlnet_conditioning_scale=list(conditioning_scales),
            generator=[
                torch.Generator(device=pipeline.device).manual_seed(s) for s in seeds[batch]
            ],
            output_type="np",
        )
        views[batch] = srgb_to_linear(np.clip(result.images, 0.0, 1.0))
    return views


def _tensor(images: np.ndarray) -> torch.Tensor:
    """(b, H, W, 3) [0, 1] -> (b, 3, H, W) float32 tensor, as the control image processor
    takes it."""
    import torch

    return torch.from_numpy(np.ascontiguousarray(images.transpose(0, 3, 1, 2)))


def _import_diffusers():
    try:
        import diffusers
        import torch
        import transformers  # noqa: F401  (the text encoder and tokenizer come from it)
    except ImportError as exc:
        raise ImportError(
            "the diffusers view backend needs diffusers and transformers: "
            "pip install 'gloss-pipeline[sd]'"
        ) from exc
    return torch, diffusers
