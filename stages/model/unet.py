"""The default backbone of `G_M`: a small pixel-space UNet with batch multi-attention.

Input per patch (channels, in order): noisy albedo z_t (3) | masked albedo (3) | keep (1) |
normals (3) | positions x `position_scale` (3) [| surface features (5) with
`config.surface_features`]; the geometry groups are left out when `config.geometry` is False. A
sinusoidal timestep embedding plus a global embedding of the reference view (a small learned
conv encoder standing in for the unCLIP image embedding) is added inside every residual block.
The geometry retrieval layers (`retrieval.CellRetrieval` with `config.retrieval_heads`,
`retrieval.PatchRetrieval` with `config.patch_retrieval`: colours of the batch's kept pixels
read out by geometry, per cell and per whole patch) add their estimates to the input. Output:
the objective's target (3 channels: v or x0). Attention (`attention.BatchMultiAttention`) sits
at the levels listed in `config.attention_levels`, and in the middle block when the coarsest
level is one of them. Diffusion runs directly on pixels: `encode` and `decode` are the identity.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from stages.model.attention import BatchMultiAttention
from stages.model.batch import Conditions
from stages.model.config import ModelConfig
from stages.model.denoiser import EncodedConditions
from stages.model.retrieval import CellRetrieval, PatchRetrieval


def timestep_embedding(t: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """Sinusoidal embedding [cos(t w_k), sin(t w_k)] of timesteps.

    t : (B,) timesteps (any real values); returns (B, dim) float32, dim even.
    """
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device) / half)
    angles = t.float()[:, None] * freqs[None]
    return torch.cat([angles.cos(), angles.sin()], dim=1)


class ReferenceEncoder(nn.Module):
    """Global embedding of the reference view: three stride-2 convs, mean pool, linear.

    forward: (1, 3, r, r) model space -> (1, embed_dim)
    """

    def __init__(self, embed_dim: int, width: int = 32):
        super().__init__()
        self.convs = nn.Sequential(
            nn.Conv2d(3, width, 3, stride=2, padding=1),
            nn.SiLU(),
            nn.Conv2d(width, 2 * width, 3, stride=2, padding=1),
            nn.SiLU(),
            nn.Conv2d(2 * width, 4 * width, 3, stride=2, padding=1),
            nn.SiLU(),
        )
        self.proj = nn.Linear(4 * width, embed_dim)

    def forward(self, reference: torch.Tensor) -> torch.Tensor:
        return self.proj(self.convs(reference).mean(dim=(2, 3)))


class ResBlock(nn.Module):
    """GroupNorm-SiLU-conv twice, with the embedding added in between; 1x1 skip on width change.

    forward: x (B, c_in, H, W), emb (B, E) -> (B, c_out, H, W)
    """

    def __init__(self, c_in: int, c_out: int, embed_dim: int, groups: int):
        super().__init__()
        self.norm1 = nn.GroupNorm(groups, c_in)
        self.conv1 = nn.Conv2d(c_in, c_out, 3, padding=1)
        self.emb = nn.Linear(embed_dim, c_out)
        self.norm2 = nn.GroupNorm(groups, c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, padding=1)
        self.skip = nn.Conv2d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, emb: torch.Tensor) -> torch.Tensor:
        h = self.conv1(F.silu(self.norm1(x)))
        h = h + self.emb(F.silu(emb))[:, :, None, None]
        h = self.conv2(F.silu(self.norm2(h)))
        return self.skip(x) + h


class Stage(nn.Module):
    """Residual blocks at one resolution, each followed by attention where the level has it."""

    def __init__(self, c_in: int, c_out: int, config: ModelConfig, attention: bool):
        super().__init__()
        e, g = config.embed_dim, config.norm_groups
        self.blocks = nn.ModuleList(
            ResBlock(c_in if i == 0 else c_out, c_out, e, g) for i in range(config.res_blocks)
        )
        self.attentions = nn.ModuleList(
            BatchMultiAttention(c_out, config.heads, config.attention_group_size, g)
            if attention
            else nn.Identity()
            for _ in range(config.res_blocks)
        )

    def forward(self, x: torch.Tensor, emb: torch.Tensor) -> torch.Tensor:
        for block, attention in zip(self.blocks, self.attentions, strict=True):
            x = attention(block(x, emb))
        return x


class PatchUNet(nn.Module):
    """Denoising UNet over a batch of patches (see the module docstring).

    forward: z_t (B, 3, H, W) model space, t (B,) float network time (`objective.network_time`),
             `EncodedConditions` -> (B, 3, H, W); H and W multiples of `config.downsample_factor`
    """

    latent_channels = 3
    latent_scale = 1

    def __init__(self, config: ModelConfig):
        super().__init__()
        if config.backbone != "unet":
            raise ValueError(f"PatchUNet needs backbone 'unet', got {config.backbone!r}")
        self.config = config
        ch, e = config.channels, config.embed_dim
        self.retrieval = CellRetrieval(config) if config.retrieval_heads else None
        self.patch_retrieval = PatchRetrieval(config) if config.patch_retrieval else None
        in_channels = self.latent_channels + sum(c for _, c in config.condition_channels)
        in_channels += sum(r.out_channels for r in (self.retrieval, self.patch_retrieval) if r)
        attn = set(config.attention_levels)
        last = config.levels - 1

        self.time_mlp = nn.Sequential(nn.Linear(e, e), nn.SiLU(), nn.Linear(e, e))
        self.reference_encoder = ReferenceEncoder(e)
        self.conv_in = nn.Conv2d(in_channels, ch[0], 3, padding=1)
        self.down = nn.ModuleList(
            Stage(ch[max(i - 1, 0)], ch[i], config, i in attn) for i in range(config.levels)
        )
        self.downsample = nn.ModuleList(
            nn.Conv2d(ch[i], ch[i], 3, stride=2, padding=1) for i in range(last)
        )
        self.mid_block1 = ResBlock(ch[last], ch[last], e, config.norm_groups)
        self.mid_attention = (
            BatchMultiAttention(
                ch[last], config.heads, config.attention_group_size, config.norm_groups
            )
            if last in attn
            else nn.Identity()
        )
        self.mid_block2 = ResBlock(ch[last], ch[last], e, config.norm_groups)
        # decoder level i: input = (level i + 1 output, upsampled, or the middle) + skip of level i
        self.up = nn.ModuleList(
            Stage(2 * ch[i], ch[i], config, i in attn) for i in range(config.levels)
        )
        # level i + 1 -> i: conv to level i's width at the coarse side, then nearest x2 (a
        # quarter of the cost of convolving after upsampling)
        self.upsample = nn.ModuleList(
            nn.Conv2d(ch[i + 1], ch[i], 3, padding=1) for i in range(last)
        )
        self.norm_out = nn.GroupNorm(config.norm_groups, ch[0])
        self.conv_out = nn.Conv2d(ch[0], self.latent_channels, 3, padding=1)

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """Pixel space is the diffusion space: identity."""
        return x

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """Identity (see `encode`)."""
        return z

    def encode_conditions(self, conditions: Conditions) -> EncodedConditions:
        """Concatenate the condition channels and resize the reference view."""
        groups = [conditions.masked_albedo, conditions.keep]
        if self.config.geometry:
            groups += [conditions.normals, conditions.positions * self.config.position_scale]
        if self.config.surface_features:
            if conditions.features is None:
                raise ValueError(
                    "this model is conditioned on surface features and the batch has none: "
                    "render its patches with render_patches(..., features=...) or re-run "
                    "build_patches / make_brush"
                )
            groups.append(conditions.features)
        size = self.config.reference_size
        reference = F.interpolate(
            conditions.reference[None], size=(size, size), mode="bilinear", antialias=True
        )[0]
        return EncodedConditions(channels=torch.cat(groups, dim=1), reference=reference)

    def forward(
        self, z_t: torch.Tensor, t: torch.Tensor, conditions: EncodedConditions
    ) -> torch.Tensor:
        b, c, h, w = z_t.shape
        f = self.config.downsample_factor
        if c != self.latent_channels or h % f or w % f:
            raise ValueError(
                f"z_t must be (B, 3, H, W) with H, W multiples of {f}, got {tuple(z_t.shape)}"
            )
        if conditions.channels.shape[0] != b or conditions.channels.shape[2:] != z_t.shape[2:]:
            raise ValueError(
                f"conditions.channels must be (B, c, H, W) = ({b}, c, {h}, {w}) like z_t, got "
                f"{tuple(conditions.channels.shape)}: pass model.encode_conditions of this batch"
            )
        if t.shape != (b,):
            raise ValueError(f"t must be (B,) = ({b},) timesteps, got {tuple(t.shape)}")

        emb = self.time_mlp(timestep_embedding(t, self.config.embed_dim))
        emb = emb + self.reference_encoder(conditions.reference[None])
        features = conditions.channels
        retrieved = [r(features) for r in (self.retrieval, self.patch_retrieval) if r]
        features = torch.cat([features, *retrieved], dim=1)
        x = self.conv_in(torch.cat([z_t, features], dim=1))
        skips = []
        for i, stage in enumerate(self.down):
            x = stage(x, emb)
            skips.append(x)
            if i < len(self.downsample):
                x = self.downsample[i](x)
        x = self.mid_block2(self.mid_attention(self.mid_block1(x, emb)), emb)
        for i in reversed(range(self.config.levels)):
            x = self.up[i](torch.cat([x, skips[i]], dim=1), emb)
            if i > 0:
                x = F.interpolate(self.upsample[i - 1](x), scale_factor=2.0, mode="nearest")
        return self.conv_out(F.silu(self.norm_out(x)))
