"""The model's settings: one frozen dataclass, stored as JSON next to every checkpoint.

The in-channel layout of the denoiser input is fixed by two fields: with `geometry` the model
sees, concatenated along channels and in this order,

    noisy albedo (3) | masked albedo (3) | keep mask (1) | normals (3) | positions (3)
    [| surface features (5), with `surface_features`]

and without `geometry` (the paper's no-geometry ablation) the geometry groups are omitted.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Literal

BACKBONES = ("unet", "sd")
# Channels of `PatchBatch.features`: `stages.views.features.FEATURE_NAMES`, one per name.
FEATURE_CHANNELS = 5
ATTENTION_MODES = ("batch", "per_patch")


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of the patch-inpainting model `G_M`.

    The widths, levels and norm groups describe the small pixel-space UNet (`backbone="unet"`);
    the SD backbone takes its architecture from the local checkpoint and uses only `backbone`,
    `sd_path`, `attention`, `attention_group`, `geometry` and `position_scale` (and needs
    `retrieval_heads` = 0).
    """

    backbone: Literal["unet", "sd"] = "unet"  # "unet": small pixel-space UNet; "sd": SD 2.1 unCLIP
    sd_path: str | None = None  # local diffusers folder (unet/, vae/, image_encoder/) for "sd"
    patch_size: int = 64  # training patch side in pixels; sets which levels get attention
    channels: tuple[int, ...] = (32, 64, 96, 128)  # feature width per level (level i: size / 2^i)
    res_blocks: int = 1  # residual blocks per level, encoder and decoder each
    attention_resolutions: tuple[int, ...] = (16, 8)  # level sides (at patch_size) with attention
    heads: int = 4  # attention heads
    attention: Literal["batch", "per_patch"] = "batch"  # all patches attend jointly, or each alone
    attention_group: int = 0  # patches per attention subgroup (bounds memory); 0: the whole batch
    geometry: bool = True  # feed camera-frame normals and relative positions (ablation: False)
    # also feed the surface features of each pixel's point (convexity fine and coarse,
    # occlusion, up-facing, height: what lies beyond the patch and the world frame), to the
    # UNet and to the cell retrieval's geometry encoder; unet only, needs geometry
    surface_features: bool = False
    # source patches of nearest geometry whose mean known albedo fills the holes of the masked
    # albedo (stages.baselines.geometry_nn.geometry_prior); 0: the patch's mean kept colour
    geometry_prior: int = 0
    position_scale: float = (
        10.0  # positions are multiplied by this (patch extents 0.05-0.3 -> O(1))
    )
    # heads of the geometry retrieval layer (retrieval.py), unet only; 0: none; None: 4 for the
    # unet, 0 for sd
    retrieval_heads: int | None = None
    patch_retrieval: bool = True  # unet: whole-patch retrieval by geometry (retrieval.py)
    retrieval_dim: int = 16  # query / key width per retrieval head
    retrieval_size: int = 8  # retrieval cells per patch side (pixels pooled into cells)
    geometry_width: int = 32  # width of the retrieval layer's geometry encoder
    embed_dim: int = 128  # width of the timestep + global (reference view) embedding
    reference_size: int = 64  # side the reference view is resized to before its encoder
    norm_groups: int = 8  # GroupNorm groups; every width must be divisible by it

    def __post_init__(self) -> None:
        object.__setattr__(self, "channels", tuple(int(c) for c in self.channels))
        object.__setattr__(
            self, "attention_resolutions", tuple(int(r) for r in self.attention_resolutions)
        )
        if self.backbone not in BACKBONES:
            raise ValueError(f"backbone must be one of {BACKBONES}, got {self.backbone!r}")
        if self.backbone == "sd" and not self.sd_path:
            raise ValueError(
                "backbone 'sd' needs sd_path: the local diffusers folder of SD 2.1 unCLIP "
                "(with unet/ and vae/)"
            )
        if self.attention not in ATTENTION_MODES:
            raise ValueError(f"attention must be one of {ATTENTION_MODES}, got {self.attention!r}")
        if self.geometry_prior < 0 or (self.geometry_prior and not self.geometry):
            raise ValueError(
                f"geometry_prior must be >= 0 and needs geometry, got {self.geometry_prior} with "
                f"geometry={self.geometry}: set geometry_prior 0 for the no-geometry model"
            )
        if self.surface_features and (self.backbone != "unet" or not self.geometry):
            raise ValueError(
                f"surface_features needs the unet backbone with geometry, got backbone "
                f"{self.backbone!r}, geometry={self.geometry}: set surface_features false"
            )
        if self.retrieval_heads is None:
            object.__setattr__(self, "retrieval_heads", 4 if self.backbone == "unet" else 0)
        if self.retrieval_heads < 0 or min(self.retrieval_dim, self.retrieval_size,
                                           self.geometry_width) < 1:
            raise ValueError(
                f"need retrieval_heads >= 0 and retrieval_dim, retrieval_size, geometry_width "
                f">= 1, got {self.retrieval_heads}, {self.retrieval_dim}, "
                f"{self.retrieval_size}, {self.geometry_width}"
            )
        if self.backbone == "sd" and self.retrieval_heads:
            raise ValueError(
                "the geometry retrieval layer belongs to the small unet backbone: set "
                "retrieval_heads = 0 with backbone 'sd'"
            )
        if self.attention_group < 0:
            raise ValueError(
                f"attention_group must be >= 0 (0 = whole batch), got {self.attention_group}"
            )
        if not self.channels:
            raise ValueError("channels must name at least one level width, got ()")
        bad = [c for c in self.channels if c % self.norm_groups]
        if bad:
            raise ValueError(
                f"every width in channels must be divisible by norm_groups={self.norm_groups}, "
                f"got {bad}: pick multiples of {self.norm_groups}"
            )
        bad = [self.channels[i] for i in self.attention_levels if self.channels[i] % self.heads]
        if bad:
            raise ValueError(
                f"widths of attention levels must be divisible by heads={self.heads}, got {bad}"
            )
        if self.patch_size % self.downsample_factor:
            raise ValueError(
                f"patch_size must be divisible by 2^(levels - 1) = {self.downsample_factor}, "
                f"got {self.patch_size}"
            )

    @property
    def levels(self) -> int:
        """Number of UNet resolution levels."""
        return len(self.channels)

    @property
    def downsample_factor(self) -> int:
        """Patch side / side of the coarsest level; input sides must be multiples of it."""
        return 2 ** (self.levels - 1)

    @property
    def attention_levels(self) -> tuple[int, ...]:
        """Indices of the levels whose side at `patch_size` is in `attention_resolutions`."""
        return tuple(
            i for i in range(self.levels) if self.patch_size // 2**i in self.attention_resolutions
        )

    @property
    def attention_group_size(self) -> int:
        """Patches per joint attention group as `multi_attention` takes it (0: whole batch)."""
        return 1 if self.attention == "per_patch" else self.attention_group

    @property
    def condition_channels(self) -> tuple[tuple[str, int], ...]:
        """(name, channels) of the conditions concatenated after the noisy albedo, in order."""
        layout = (("masked_albedo", 3), ("keep", 1))
        if not self.geometry:
            return layout
        layout = (*layout, ("normals", 3), ("positions", 3))
        return (*layout, ("features", FEATURE_CHANNELS)) if self.surface_features else layout

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (tuples become lists)."""
        return {
            k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelConfig:
        """Inverse of `to_dict`; unknown keys are an error (a checkpoint from another version)."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(
                f"unknown ModelConfig keys {unknown}; expected a subset of {sorted(known)}: "
                "was the checkpoint written by another version of stages/model?"
            )
        return cls(**data)
