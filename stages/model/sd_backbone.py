"""The paper's backbone: the SD 2.1 unCLIP UNet with extra input channels and batch attention.

Optional (extra `sd`: `pip install -e '.[sd]'`); diffusers is imported only here, and only local
files are read (`local_files_only=True`): nothing is downloaded.

What changes against the pretrained model (paper 3.3):
- `conv_in` is widened from 4 to 4 + conditions channels; the new input channels start at zero,
  so the initial output equals the unmodified UNet's.
- Conditions are VAE-encoded: masked albedo, normals and positions (x `position_scale`, clamped to
  [-1, 1]) each give 4 latent channels; the keep mask is min-pooled to the latent size.
- Every self-attention processor ("attn1") runs batch multi-attention (`attention.multi_attention`);
  cross-attention is unchanged and sees the empty prompt's text embedding.
- The unCLIP image embedding comes from the reference view: the CLIP image encoder of the local
  folder (`image_encoder/`) when present, else a small learned encoder (the pixel UNet's
  `ReferenceEncoder`), followed by the noise-level embedding of level 0 as in
  `StableUnCLIPImg2ImgPipeline.noise_image_embeddings`.
- Timesteps: diffusers counts 0..T-1, the paper 1..T; the UNet gets t - 1.
The VAE and the CLIP encoders are frozen (no gradients, not in checkpoints or the EMA).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from stages.model.attention import multi_attention
from stages.model.batch import Conditions
from stages.model.config import ModelConfig
from stages.model.denoiser import EncodedConditions
from stages.model.losses import min_pool
from stages.model.unet import ReferenceEncoder

_INSTALL_HINT = "the SD backbone needs diffusers: pip install -e '.[sd]' (or pip install diffusers)"
_CLIP_SIZE = 224
_CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
_CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


def _diffusers() -> Any:
    try:
        import diffusers
    except ImportError as error:
        raise ImportError(_INSTALL_HINT) from error
    return diffusers


class BatchAttentionProcessor:
    """A diffusers attention processor for self-attention over groups of patches.

    Same computation as diffusers' `AttnProcessor2_0` for self-attention, except that the tokens
    of `group_size` patches (0 = the whole batch, 1 = per patch) form one sequence.
    """

    def __init__(self, group_size: int = 0):
        self.group_size = group_size

    def __call__(
        self,
        attn: Any,
        hidden_states: torch.Tensor,
        encoder_hidden_states: torch.Tensor | None = None,
        attention_mask: torch.Tensor | None = None,
        temb: torch.Tensor | None = None,
        **kwargs: Any,
    ) -> torch.Tensor:
        if encoder_hidden_states is not None or attention_mask is not None:
            raise ValueError(
                "BatchAttentionProcessor is for self-attention (attn1) only, got "
                "encoder_hidden_states or an attention mask"
            )
        if attn.norm_q is not None or attn.norm_k is not None:
            raise ValueError("BatchAttentionProcessor does not support q/k normalisation layers")
        residual = hidden_states
        if attn.spatial_norm is not None:
            hidden_states = attn.spatial_norm(hidden_states, temb)
        image_like = hidden_states.ndim == 4
        if image_like:
            b, c, h, w = hidden_states.shape
            hidden_states = hidden_states.view(b, c, h * w).transpose(1, 2)
        if attn.group_norm is not None:
            hidden_states = attn.group_norm(hidden_states.transpose(1, 2)).transpose(1, 2)
        q, k, v = attn.to_q(hidden_states), attn.to_k(hidden_states), attn.to_v(hidden_states)
        hidden_states = multi_attention(q, k, v, attn.heads, self.group_size).to(q.dtype)
        hidden_states = attn.to_out[1](attn.to_out[0](hidden_states))
        if image_like:
            hidden_states = hidden_states.transpose(1, 2).reshape(b, c, h, w)
        if attn.residual_connection:
            hidden_states = hidden_states + residual
        return hidden_states / attn.rescale_output_factor


class SDBackbone(nn.Module):
    """`G_M` on a diffusers UNet2DConditionModel (unCLIP: class_embed_type "projection").

    unet         : the pretrained UNet, modified in place (conv_in widened, processors replaced)
    vae          : its AutoencoderKL (frozen)
    image_encoder: optional transformers CLIPVisionModelWithProjection (frozen)
    empty_prompt : optional (1, L, cross_attention_dim) text embedding of "" (default zeros)
    forward      : z_t (B, 4, h, w), t (B,) int64 in 1..T, `EncodedConditions` -> v (B, 4, h, w)
    """

    def __init__(
        self,
        unet: nn.Module,
        vae: nn.Module,
        config: ModelConfig,
        image_encoder: nn.Module | None = None,
        empty_prompt: torch.Tensor | None = None,
    ):
        super().__init__()
        if unet.config.class_embed_type != "projection":
            raise ValueError(
                "the SD backbone needs an unCLIP UNet (class_embed_type 'projection', as in SD 2.1 "
                f"unCLIP), got class_embed_type={unet.config.class_embed_type!r}"
            )
        self.config = config
        self.latent_channels = int(vae.config.latent_channels)
        self.latent_scale = 2 ** (len(vae.config.block_out_channels) - 1)
        self.scaling_factor = float(vae.config.scaling_factor)
        self.unet = unet
        self.vae = vae.eval().requires_grad_(False)
        self.image_encoder = (
            image_encoder.eval().requires_grad_(False) if image_encoder is not None else None
        )
        class_dim = int(unet.config.projection_class_embeddings_input_dim)
        self.image_embed_dim = class_dim // 2  # unCLIP: [image embedding, noise-level embedding]
        self.reference_encoder = (
            ReferenceEncoder(self.image_embed_dim) if image_encoder is None else None
        )
        if empty_prompt is None:
            empty_prompt = torch.zeros(1, 1, int(unet.config.cross_attention_dim))
        # frozen inputs, rebuilt with the model, not saved in checkpoints
        self.register_buffer("empty_prompt", empty_prompt.detach().clone(), persistent=False)
        level = _diffusers().models.embeddings.get_timestep_embedding(
            torch.zeros(1), self.image_embed_dim, flip_sin_to_cos=True, downscale_freq_shift=0
        )
        self.register_buffer("noise_level_embedding", level, persistent=False)
        self._widen_conv_in()
        processors = {
            name: BatchAttentionProcessor(config.attention_group_size)
            if name.endswith("attn1.processor")
            else processor
            for name, processor in unet.attn_processors.items()
        }
        unet.set_attn_processor(processors)

    @classmethod
    def from_local(cls, config: ModelConfig) -> SDBackbone:
        """Load unet/, vae/ and, when present, image_encoder/ and text_encoder/ + tokenizer/
        from the local diffusers folder `config.sd_path` (never downloading)."""
        diffusers = _diffusers()
        root = Path(config.sd_path or "")
        for part in ("unet", "vae"):
            if not (root / part).is_dir():
                raise FileNotFoundError(
                    f"{root / part} not found: sd_path must be a local diffusers folder of SD 2.1 "
                    "unCLIP (e.g. stabilityai/stable-diffusion-2-1-unclip) with unet/ and vae/"
                )
        load = {"local_files_only": True}
        unet = diffusers.UNet2DConditionModel.from_pretrained(root, subfolder="unet", **load)
        vae = diffusers.AutoencoderKL.from_pretrained(root, subfolder="vae", **load)
        image_encoder = empty_prompt = None
        if (root / "image_encoder").is_dir():
            from transformers import CLIPVisionModelWithProjection

            image_encoder = CLIPVisionModelWithProjection.from_pretrained(
                root, subfolder="image_encoder", **load
            )
        if (root / "text_encoder").is_dir() and (root / "tokenizer").is_dir():
            from transformers import CLIPTextModel, CLIPTokenizer

            tokenizer = CLIPTokenizer.from_pretrained(root, subfolder="tokenizer", **load)
            text_encoder = CLIPTextModel.from_pretrained(root, subfolder="text_encoder", **load)
            tokens = tokenizer(
                "", padding="max_length", max_length=tokenizer.model_max_length,
                return_tensors="pt",
            )  # fmt: skip
            with torch.no_grad():
                empty_prompt = text_encoder(tokens.input_ids)[0]
        return cls(unet, vae, config, image_encoder=image_encoder, empty_prompt=empty_prompt)

    def train(self, mode: bool = True) -> SDBackbone:
        """Train mode for the UNet and the learned encoder; the frozen encoders stay in eval."""
        super().train(mode)
        self.vae.eval()
        if self.image_encoder is not None:
            self.image_encoder.eval()
        return self

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) in [-1, 1] -> VAE latent mean x scaling factor, (B, 4, H / s, W / s)."""
        return self.vae.encode(x).latent_dist.mean * self.scaling_factor

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """Latents -> (B, 3, H, W) images in model space (gradients flow through the decoder)."""
        return self.vae.decode(z / self.scaling_factor).sample

    @torch.no_grad()
    def encode_conditions(self, conditions: Conditions) -> EncodedConditions:
        """VAE-encode the image conditions, min-pool the keep mask, size the reference view."""
        groups = [
            self.encode(conditions.masked_albedo),
            min_pool(conditions.keep, self.latent_scale),
        ]
        if self.config.geometry:
            positions = (conditions.positions * self.config.position_scale).clamp(-1.0, 1.0)
            groups += [self.encode(conditions.normals), self.encode(positions)]
        size = _CLIP_SIZE if self.image_encoder is not None else self.config.reference_size
        reference = F.interpolate(
            conditions.reference[None], size=(size, size), mode="bilinear", antialias=True
        )[0]
        return EncodedConditions(channels=torch.cat(groups, dim=1), reference=reference)

    def class_labels(self, reference: torch.Tensor) -> torch.Tensor:
        """unCLIP class labels (1, 2 d): [image embedding of the reference, noise level 0]."""
        if self.image_encoder is not None:
            with torch.no_grad():
                embeds = self.image_encoder(pixel_values=_clip_pixels(reference)).image_embeds
        else:
            embeds = self.reference_encoder(reference[None])
        return torch.cat([embeds, self.noise_level_embedding.to(embeds.dtype)], dim=1)

    def forward(
        self, z_t: torch.Tensor, t: torch.Tensor, conditions: EncodedConditions
    ) -> torch.Tensor:
        b = z_t.shape[0]
        if conditions.channels.shape[0] != b or conditions.channels.shape[2:] != z_t.shape[2:]:
            raise ValueError(
                f"conditions.channels {tuple(conditions.channels.shape)} do not match z_t "
                f"{tuple(z_t.shape)}: pass model.encode_conditions of this batch"
            )
        sample = torch.cat([z_t, conditions.channels], dim=1)
        prompt = self.empty_prompt.expand(b, -1, -1)
        labels = self.class_labels(conditions.reference).expand(b, -1)
        return self.unet(sample, t - 1, encoder_hidden_states=prompt, class_labels=labels).sample

    def _widen_conv_in(self) -> None:
        """conv_in from 4 to 4 + conditions input channels, the new ones zero-initialised."""
        old = self.unet.conv_in
        extra = sum(
            1 if name == "keep" else self.latent_channels
            for name, _ in self.config.condition_channels
        )
        new = nn.Conv2d(
            old.in_channels + extra, old.out_channels, old.kernel_size, old.stride, old.padding
        ).to(old.weight.device, old.weight.dtype)
        with torch.no_grad():
            new.weight.zero_()
            new.weight[:, : old.in_channels] = old.weight
            new.bias.copy_(old.bias)
        self.unet.conv_in = new
        self.unet.register_to_config(in_channels=new.in_channels)


def _clip_pixels(reference: torch.Tensor) -> torch.Tensor:
    """(3, 224, 224) model-space linear albedo -> (1, 3, 224, 224) CLIP input (sRGB, normalised)."""
    linear = ((reference + 1.0) / 2.0).clamp(0.0, 1.0)
    srgb = torch.where(
        linear <= 0.0031308, 12.92 * linear, 1.055 * linear.clamp(min=1e-8) ** (1 / 2.4) - 0.055
    )
    mean = torch.tensor(_CLIP_MEAN, device=reference.device)[:, None, None]
    std = torch.tensor(_CLIP_STD, device=reference.device)[:, None, None]
    return ((srgb - mean) / std)[None]
