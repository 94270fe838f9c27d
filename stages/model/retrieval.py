"""Geometry retrieval: batch multi-attention whose queries and keys see only geometry and whose
values are the colours the batch already knows. Two layers, at two scales:
`CellRetrieval` (below) per cell of a grid, and `PatchRetrieval` per whole patch.

The paper's batch multi-attention lets a patch copy texture from any geometrically similar patch
of the batch, but a small model trained for minutes on a CPU does not discover that by itself:
its fills take the training set's average hue. This layer builds the copy in. A small conv
encoder turns each pixel's geometry (camera-frame normals, relative positions, and the surface
features with `config.surface_features`) into an embedding; on a grid of `size` x `size` cells
per patch, every cell (query) attends to the cells of all patches of its attention group whose
pixels are all kept (keys), with query and key projections of the geometry embedding, and reads
out their mean kept colour (values, model space). Each of the `heads` heads gives one colour
estimate per cell, a convex combination of colours present in the batch, so it follows the
batch's palette whatever it is: colour comes from context, the learned part is only *which*
geometry matches. The estimates, upsampled to pixels, plus a support channel (1 where the group
had any key) enter the UNet beside the other conditions.

Ablations follow the model's settings: without geometry the queries and keys are constant and
every head returns the group's mean kept colour; with per-patch attention a patch retrieves from
its own kept cells only.

`PatchRetrieval` is the learned form of the `geometry_nn` baseline: every patch compares its
whole geometry, as multi-scale statistics of its camera-frame normals on a coarse grid mapped
through a small learned network, with every other patch of its group under the four quarter
turns of the image plane (a local camera's "up" is arbitrary), and reads out the softmax-weighted
mean of their kept colours, turned to match, pixel for pixel. It carries the layout of a matching
patch (scales, creases), which per-cell retrieval averages away.

Shapes: channels (B, c, H, W) in `ModelConfig.condition_channels` layout -> (B, 3 heads + 1, H, W)
for `CellRetrieval`, (B, 4, H, W) for `PatchRetrieval`.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from stages.model.config import FEATURE_CHANNELS, ModelConfig

# A cell is a key when at least this share of its pixels is kept (all of them, up to rounding).
_FULL = 0.999


class CellRetrieval(nn.Module):
    """See the module docstring. forward: condition channels -> retrieved colours + support."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.heads, self.dim = config.retrieval_heads, config.retrieval_dim
        self.size = config.retrieval_size
        self.group_size = config.attention_group_size
        width = config.geometry_width
        # normals and positions, then the surface features when the model has them
        self.geometry_channels = 6 + (FEATURE_CHANNELS if config.surface_features else 0)
        self.encoder = (
            nn.Sequential(
                nn.Conv2d(self.geometry_channels, width, 3, padding=1),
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
            geometry = F.adaptive_avg_pool2d(channels[:, 4:4 + self.geometry_channels],
                                             min(2 * s, h))
            embedding = F.adaptive_avg_pool2d(self.encoder(geometry), s)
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
            out[group] = y.reshape(self.heads, n, s * s, 3).transpose(0, 1).to(out.dtype)
            support[group] = 1.0
        grid = torch.cat([out.permute(0, 1, 3, 2).reshape(b, 3 * self.heads, s * s), support], 1)
        grid = grid.reshape(b, self.out_channels, s, s)
        return F.interpolate(grid, size=(h, w), mode="bilinear", align_corners=False)

    def _tokens(self, x: torch.Tensor) -> torch.Tensor:
        """(B, heads * dim, s, s) -> (B, heads, s * s, dim)."""
        b = x.shape[0]
        return x.reshape(b, self.heads, self.dim, -1).transpose(2, 3)


class PatchRetrieval(nn.Module):
    """See the module docstring. forward: condition channels -> (B, 4, H, W): the retrieved
    colour (model space, 0 where nothing arrives) and the weight of kept colour arriving."""

    out_channels = 4

    def __init__(self, config: ModelConfig, grid: int = 4, width: int = 32):
        super().__init__()
        self.group_size = config.attention_group_size
        self.geometry = config.geometry
        self.grid = grid
        self.descriptor = nn.Sequential(nn.Conv2d(12, width, 1), nn.SiLU(), nn.Conv2d(width, 16, 1))
        self.log_scale = nn.Parameter(torch.tensor(math.log(4.0)))

    def forward(self, channels: torch.Tensor) -> torch.Tensor:
        b, _, h, w = channels.shape
        colour, keep = channels[:, :3], channels[:, 3:4]
        # 1. Descriptors of every patch under the four quarter turns: (4, B, 16, g, g) and the
        #    coverage of each grid cell (4, B, 1, g, g). Without geometry every candidate looks
        #    alike (and every cell counts as covered).
        if self.geometry:
            normals = channels[:, 4:7]
            stats, cover = _normal_statistics(normals, (normals != 0).any(1, True), self.grid)
            turned = [_turn_statistics(stats, r) for r in range(4)]
            descriptors = torch.stack([self.descriptor(x) for x in turned])
            covers = torch.stack([torch.rot90(cover, r, dims=(2, 3)) for r in range(4)])
        else:
            descriptors = channels.new_zeros((4, b, 16, self.grid, self.grid))
            covers = channels.new_ones((4, b, 1, self.grid, self.grid))
        # 2. Candidates' kept colours turned the same way: (4, B, 3, H, W), (4, B, 1, H, W).
        values = torch.stack([torch.rot90(colour * keep, r, dims=(2, 3)) for r in range(4)])
        kept = torch.stack([torch.rot90(keep, r, dims=(2, 3)) for r in range(4)])
        out = channels.new_zeros((b, 4, h, w))
        g = b if self.group_size == 0 else self.group_size
        for start in range(0, b, g):
            idx = torch.arange(start, min(start + g, b), device=channels.device)
            if len(idx) < 2:
                continue
            # 3. Distance of each patch (unturned) to each other patch under each turn, over
            #    the grid cells covered in both: (n, 4, n).
            d0, c0 = descriptors[0, idx], covers[0, idx]
            dj, cj = descriptors[:, idx], covers[:, idx]
            both = c0[:, None, None] * cj[None]  # (n, 4, n, 1, g, g)
            diff = (d0[:, None, None] - dj[None]).square().sum(3, keepdim=True)
            dist = (both * diff).sum((3, 4, 5)) / both.sum((3, 4, 5)).clamp(min=1e-6)
            logits = -self.log_scale.exp() * dist
            n = len(idx)
            self_pair = torch.eye(n, dtype=torch.bool, device=channels.device)[:, None, :]
            logits = logits.masked_fill(self_pair.expand(n, 4, n), float("-inf"))
            weights = torch.softmax(logits.reshape(n, -1), dim=1).reshape(n, 4, n)
            # 4. Weighted kept colours, normalised per pixel by the kept weight arriving.
            v = values[:, idx].transpose(0, 1).reshape(4 * n, 3, h, w)  # (turn-major per j)
            k = kept[:, idx].transpose(0, 1).reshape(4 * n, 1, h, w)
            wts = weights.transpose(1, 2).reshape(n, 4 * n)  # (i, j * 4 + r)
            mass = torch.einsum("ik,kchw->ichw", wts, k)
            total = torch.einsum("ik,kchw->ichw", wts, v)
            out[idx, :3] = (total / mass.clamp(min=1e-6)).to(out.dtype)
            out[idx, 3:] = mass.to(out.dtype)
        return out


def _normal_statistics(
    normals: torch.Tensor, covered: torch.Tensor, grid: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Coverage-weighted mean and standard deviation of camera-frame normals over windows of
    about H/8 and H/4 pixels (odd sides, centred, so a quarter turn of the patch turns them
    exactly), pooled to a grid x grid: (B, 12, g, g) as [mean(3), std(3)] per window, and
    whether each cell is at least half covered (B, 1, g, g)."""
    m = covered.float()
    h = normals.shape[-1]
    parts = []
    for window in (2 * (h // 16) + 1, 2 * (h // 8) + 1):
        pad = window // 2
        mass = F.avg_pool2d(m, window, 1, pad, count_include_pad=True)
        first = F.avg_pool2d(normals * m, window, 1, pad, count_include_pad=True)
        second = F.avg_pool2d(normals.square() * m, window, 1, pad, count_include_pad=True)
        mean = first / mass.clamp(min=1e-6)
        std = (second / mass.clamp(min=1e-6) - mean.square()).clamp(min=0.0).add(1e-6).sqrt()
        parts += [mean, std]
    stats = torch.cat(parts, 1)
    cover = F.adaptive_avg_pool2d(m, grid)
    cells = F.adaptive_avg_pool2d(stats * m, grid) / cover.clamp(min=1e-6)
    return cells, (cover >= 0.5).float()


def _turn_statistics(stats: torch.Tensor, turns: int) -> torch.Tensor:
    """Normal statistics of the patch turned by `turns` quarter turns counter-clockwise in the
    image plane: the grid turns, and a quarter turn maps a mean normal's (x, y) to (-y, x) and
    its standard deviations' (x, y) to (y, x)."""
    x = torch.rot90(stats, turns, dims=(2, 3))
    parts = list(x.split(3, dim=1))  # mean, std, mean, std
    for _ in range(turns % 4):
        parts = [torch.stack([-p[:, 1], p[:, 0], p[:, 2]], 1) if i % 2 == 0 else
                 torch.stack([p[:, 1], p[:, 0], p[:, 2]], 1) for i, p in enumerate(parts)]
    return torch.cat(parts, 1)
