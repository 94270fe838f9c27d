"""Training masks (paper 3.4): which known pixels of a patch are hidden from the model.

Each patch of a batch independently gets one of
- a *full* mask: everything hidden, so the patch must be completed from the other patches;
- an *irregular* mask in the style of LaMa (Suvorov et al. 2022, its "thick" generator): a few
  thick random-walk strokes and axis-aligned boxes, with lengths and widths scaled to the patch;
- *no* mask: nothing hidden, like the fully known reference patches the model sees at inference.
All randomness comes from the `torch.Generator` passed in, so masks are a function of its state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class MaskMixture:
    """Probabilities of the mask kinds (normalised by their sum) and the irregular-mask shape,
    lengths as fractions of the patch side (LaMa's thick masks at 256 px: strokes up to 100 px
    wide, steps up to 200 px, boxes 30-150 px)."""

    full: float = 0.25  # the whole patch hidden
    irregular: float = 0.6  # strokes and boxes
    none: float = 0.15  # nothing hidden (reference-like patches)
    max_strokes: int = 4  # strokes per irregular mask, 1..max
    max_vertices: int = 6  # random-walk vertices per stroke, 2..max
    max_width: float = 0.4  # stroke width, 0.05..max
    max_step: float = 0.5  # length of one stroke segment, 0.1..max
    max_angle: float = 4.0  # turn between segments, radians, +-max / 2 (LaMa's max_angle)
    max_boxes: int = 2  # boxes per irregular mask, 0..max
    box_size: tuple[float, float] = (0.12, 0.6)  # box side range

    def __post_init__(self) -> None:
        weights = (self.full, self.irregular, self.none)
        if min(weights) < 0 or sum(weights) <= 0:
            raise ValueError(
                f"mask probabilities (full, irregular, none) must be >= 0 with a positive sum, "
                f"got {weights}"
            )


def sample_hidden_masks(
    count: int, size: int, generator: torch.Generator, mixture: MaskMixture = MaskMixture()
) -> torch.Tensor:
    """Hidden masks for `count` patches of side `size`.

    returns (count, 1, size, size) float32 {0, 1} on the CPU, 1 = hidden from the model; the
    model's keep mask is known * (1 - hidden).
    """
    probs = torch.tensor([mixture.full, mixture.irregular, mixture.none], dtype=torch.float64)
    kinds = torch.multinomial(probs, count, replacement=True, generator=generator)
    masks = torch.zeros(count, 1, size, size)
    for i, kind in enumerate(kinds.tolist()):
        if kind == 0:
            masks[i, 0] = 1.0
        elif kind == 1:
            masks[i, 0] = irregular_mask(size, generator, mixture)
    return masks


def irregular_mask(size: int, generator: torch.Generator, mixture: MaskMixture) -> torch.Tensor:
    """Union of thick random-walk strokes and boxes: (size, size) float32 {0, 1}, 1 = hidden."""
    ys, xs = torch.meshgrid(torch.arange(size) + 0.5, torch.arange(size) + 0.5, indexing="ij")
    pixels = torch.stack([xs.reshape(-1), ys.reshape(-1)], dim=1)  # (size^2, 2), pixel centres
    hidden = torch.zeros(size * size, dtype=torch.bool)

    def uniform(low: float, high: float) -> float:
        return low + (high - low) * float(torch.rand((), generator=generator))

    def integer(low: int, high: int) -> int:  # inclusive
        return int(torch.randint(low, high + 1, (), generator=generator))

    for _ in range(integer(1, mixture.max_strokes)):
        point = torch.tensor([uniform(0, size), uniform(0, size)])
        angle = uniform(0, 2 * math.pi)
        width = uniform(0.05, mixture.max_width) * size
        for _ in range(integer(2, mixture.max_vertices) - 1):
            angle += uniform(-mixture.max_angle / 2, mixture.max_angle / 2)
            step = uniform(0.1, mixture.max_step) * size
            end = point + step * torch.tensor([math.cos(angle), math.sin(angle)])
            end = end.clamp(0, size)
            hidden |= _segment_distance(pixels, point, end) <= width / 2
            point = end
    for _ in range(integer(0, mixture.max_boxes)):
        w, h = (uniform(*mixture.box_size) * size for _ in range(2))
        x0, y0 = uniform(0, size - w), uniform(0, size - h)
        hidden |= (
            (pixels[:, 0] >= x0)
            & (pixels[:, 0] <= x0 + w)
            & (pixels[:, 1] >= y0)
            & (pixels[:, 1] <= y0 + h)
        )
    return hidden.reshape(size, size).float()


def _segment_distance(points: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Distance of points (N, 2) to the segment a-b ((2,) each): (N,)."""
    ab = b - a
    t = ((points - a) @ ab / (ab @ ab).clamp(min=1e-12)).clamp(0.0, 1.0)
    return (points - (a + t[:, None] * ab)).norm(dim=1)
