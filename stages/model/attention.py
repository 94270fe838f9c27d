"""Batch multi-attention (paper 3.3): self-attention over the pixels of all patches of a batch.

A batch of feature maps X (B, C, H, W) becomes one token sequence X' (1, B*H*W, C), so every
pixel of every patch attends to every pixel of every other patch and the model can copy texture
from any geometrically similar patch. Attention is quadratic in B*H*W; subgroups of g patches
(g*H*W tokens each) bound the memory. Per-patch attention (g = 1) is the paper's ablation.
Nothing depends on the batch size, so a model trained at batch 8 runs at any batch size.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def multi_attention(
    q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, heads: int, group_size: int = 0
) -> torch.Tensor:
    """Scaled dot-product attention where groups of patches share one token sequence.

    q, k, v    : (B, N, C) float, N tokens per patch (pixels), C = heads * head channels
    heads      : number of attention heads
    group_size : patches per joint sequence; 0 = all B patches, 1 = each patch alone. When B is
                 not a multiple of it the last group is smaller.
    returns    : (B, N, C), same dtype as q
    """
    if q.ndim != 3 or q.shape != k.shape or q.shape != v.shape:
        raise ValueError(
            f"q, k, v must all be (B, N, C), got {tuple(q.shape)}, {tuple(k.shape)}, "
            f"{tuple(v.shape)}"
        )
    b, _, c = q.shape
    if b == 0:
        raise ValueError("multi_attention needs at least one patch, got an empty batch")
    if c % heads:
        raise ValueError(f"channels must be divisible by heads={heads}, got C={c}")
    if group_size < 0:
        raise ValueError(f"group_size must be >= 0 (0 = whole batch), got {group_size}")
    g = b if group_size == 0 else min(group_size, b)
    full = b - b % g
    out = _grouped_attention(q[:full], k[:full], v[:full], heads, g)
    if full < b:  # the trailing partial group is one shorter sequence
        rest = _grouped_attention(q[full:], k[full:], v[full:], heads, b - full)
        out = torch.cat([out, rest])
    return out


class BatchMultiAttention(nn.Module):
    """Residual self-attention block over feature maps: x + W_o Attn(GroupNorm(x)).

    channels   : feature channels C (divisible by `heads` and `norm_groups`)
    group_size : patches per joint sequence (0 = whole batch, 1 = per-patch ablation)
    forward    : x (B, C, H, W) -> (B, C, H, W)
    """

    def __init__(self, channels: int, heads: int, group_size: int = 0, norm_groups: int = 8):
        super().__init__()
        self.heads = heads
        self.group_size = group_size
        self.norm = nn.GroupNorm(norm_groups, channels)
        self.qkv = nn.Linear(channels, 3 * channels)
        self.out = nn.Linear(channels, channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x.shape
        tokens = self.norm(x).flatten(2).transpose(1, 2)  # (B, H*W, C)
        q, k, v = self.qkv(tokens).chunk(3, dim=-1)
        y = self.out(multi_attention(q, k, v, self.heads, self.group_size))
        return x + y.transpose(1, 2).reshape(b, c, h, w)


def _grouped_attention(
    q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, heads: int, size: int
) -> torch.Tensor:
    """Attention over (P, N, C) tokens with P a multiple of `size`: each run of `size` patches
    forms one sequence of size * N tokens."""
    p, n, c = q.shape

    def split(x: torch.Tensor) -> torch.Tensor:  # -> (P / size, heads, size * N, C / heads)
        return x.reshape(p // size, size * n, heads, c // heads).transpose(1, 2)

    y = F.scaled_dot_product_attention(split(q), split(k), split(v))
    return y.transpose(1, 2).reshape(p, n, c)
