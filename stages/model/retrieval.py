"""Geometry retrieval: batch multi-attention whose queries and keys see only geometry and whose
values are the colours the batch already knows.

The paper's batch multi-attention lets a patch copy texture from any geometrically similar patch
of the batch, but a small model trained for minutes on a CPU does not discover that by itself:
its fills take the training set's average hue. This layer builds the copy in. A small conv
encoder turns each pixel's geometry (camera-frame normals, relative positions) into an
embedding; on a grid of `size` x `size` cells per patch, every cell (query) attends to the cells
of all patches of its attention group whose pixels are all kept (keys), with query and key
projections of the geometry embedding, and reads out their mean kept colour (values, model
space). Each of the `heads` heads gives one colour estimate per cell, a convex combination of
colours present in the batch, so it follows the batch's palette whatever it is: colour comes
from context, the learned part is only *which* geometry matches. The estimates, upsampled to
pixels, plus a support channel (1 where the group had any key) enter the UNet beside the other
conditions.

Ablations follow the model's settings: without geometry the queries and keys are constant and
every head returns the group's mean kept colour; with per-patch attention a patch retrieves from
its own kept cells only.

Shapes: channels (B, c, H, W) in `ModelConfig.condition_channels` layout -> (B, 3 heads + 1, H, W).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from stages.model.config import ModelConfig

# A cell is a key when at least this share of its pixels is kept (all of them, up to rounding).
_FULL = 0.999


class GeometryRetrieval(nn.Module):
    """See the module docstring. forward: condition channels -> retrieved colours + support."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.heads, self.dim = config.retrieval_heads, config.retrieval_dim
        self.size = config.retrieval_size
        self.group_size = config.attention_group_size
        width = config.geometry_width
        self.encoder = (
            nn.Sequential(
                nn.Conv2d(6, width, 3, padding=1),
                nn.SiLU(),
                nn.Conv2d(width, width, 3, padding=1),
                nn.SiLU(),
                nn.Conv2d(width, width, 3, padding=1),
            )
            if config.geometry
            else None
        )
        self.width = width
        self.query = nn.Conv2d(width, self.heads * self.dim, 1)
        self.key = nn.Conv2d(width, self.heads * self.dim, 1)

    @property
    def out_channels(self) -> int:
        """3 colour channels per head plus the support channel."""
        return 3 * self.heads + 1

    def forward(self, channels: torch.Tensor) -> torch.Tensor:
        b, _, h, w = channels.shape
        colour, keep = channels[:, :3], channels[:, 3:4]
        s = min(self.size, h, w)
        # 1. Geometry embedding per cell (constant without geometry).
        if self.encoder is not None:
            embedding = F.adaptive_avg_pool2d(self.encoder(channels[:, 4:10]), s)
        else:
            embedding = channels.new_zeros((b, self.width, s, s))
        # 2. Cells: mean kept colour, and which cells are fully kept (the keys).
        kept = F.adaptive_avg_pool2d(keep, s)
        cell_colour = F.adaptive_avg_pool2d(colour * keep, s) / kept.clamp(min=1e-6)
        queries = self._tokens(self.query(embedding))  # (B, heads, s*s, dim)
        keys = self._tokens(self.key(embedding))
        values = cell_colour.flatten(2).transpose(1, 2)  # (B, s*s, 3)
        valid = (kept >= _FULL).flatten(1)  # (B, s*s)
        # 3. Attention within each group of patches, over its valid cells only.
        out = channels.new_zeros((b, self.heads, s * s, 3))
        support = channels.new_zeros((b, 1, s * s))
        g = b if self.group_size == 0 else self.group_size
        for start in range(0, b, g):
            group = slice(start, min(start + g, b))
            mask = valid[group].reshape(-1)
            if not bool(mask.any()):
                continue
            n = group.stop - group.start
            q = queries[group].transpose(0, 1).reshape(1, self.heads, n * s * s, self.dim)
            k = keys[group].transpose(0, 1).reshape(self.heads, n * s * s, self.dim)[:, mask]
            v = values[group].reshape(n * s * s, 3)[mask].expand(self.heads, -1, -1)
            y = F.scaled_dot_product_attention(q, k[None], v[None])[0]  # (heads, n*s*s, 3)
            out[group] = y.reshape(self.heads, n, s * s, 3).transpose(0, 1)
            support[group] = 1.0
        grid = torch.cat([out.permute(0, 1, 3, 2).reshape(b, 3 * self.heads, s * s), support], 1)
        grid = grid.reshape(b, self.out_channels, s, s)
        return F.interpolate(grid, size=(h, w), mode="bilinear", align_corners=False)

    def _tokens(self, x: torch.Tensor) -> torch.Tensor:
        """(B, heads * dim, s, s) -> (B, heads, s * s, dim)."""
        b = x.shape[0]
        return x.reshape(b, self.heads, self.dim, -1).transpose(2, 3)
