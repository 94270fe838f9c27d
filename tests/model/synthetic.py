"""Tiny procedural patch batches and configs for the model tests (no meshes, no files)."""

from __future__ import annotations

import torch

from stages.model.batch import PatchBatch
from stages.model.config import ModelConfig


def tiny_config(**overrides: object) -> ModelConfig:
    """A two-level UNet on 16 x 16 patches with attention at 8 x 8 (fast on a CPU)."""
    settings: dict[str, object] = {
        "patch_size": 16,
        "channels": (16, 32),
        "attention_resolutions": (8,),
        "heads": 2,
        "embed_dim": 32,
        "reference_size": 16,
    }
    settings.update(overrides)
    return ModelConfig(**settings)


def synthetic_batch(count: int = 4, size: int = 16, seed: int = 0) -> PatchBatch:
    """Patches of a bumpy surface whose albedo follows the geometry (stripes along the normal's
    tilt plus a colour per patch), a circular coverage and a known half-plane."""
    g = torch.Generator().manual_seed(seed)
    ys, xs = torch.meshgrid(torch.linspace(-1, 1, size), torch.linspace(-1, 1, size), indexing="ij")
    freq = 2.0 + 4.0 * torch.rand(count, 1, 1, generator=g)
    phase = 6.28 * torch.rand(count, 1, 1, generator=g)
    height = 0.3 * torch.sin(freq * xs + phase) * torch.cos(freq * ys)
    gx, gy = torch.gradient(height, dim=(1, 2))
    normals = torch.stack([-gy, -gx, torch.full_like(gx, 2.0 / size)], dim=1)
    normals = normals / normals.norm(dim=1, keepdim=True)
    positions = 0.1 * torch.stack([xs.expand(count, -1, -1), ys.expand(count, -1, -1), height], 1)
    base = torch.rand(count, 3, 1, 1, generator=g)
    albedo = (0.5 * base + 0.5 * (normals[:, :1] > 0).float()).clamp(0, 1).expand(-1, 3, -1, -1)
    coverage = ((xs**2 + ys**2) < 0.95).float().expand(count, 1, -1, -1)
    angle = 6.28 * torch.rand(count, 1, 1, generator=g)
    offset = -0.2 + torch.rand(count, 1, 1, generator=g)
    inside = (xs * angle.cos() + ys * angle.sin()) < offset  # a random half-plane is known
    known = coverage * inside[:, None].float()
    return PatchBatch(
        albedo=albedo.contiguous() * coverage,
        known=known,
        coverage=coverage.contiguous(),
        normals=normals * coverage,
        positions=positions * coverage,
        reference=torch.rand(3, 32, 32, generator=g),
    )
