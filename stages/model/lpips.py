"""LPIPS (Zhang et al. 2018, VGG variant) as a masked image-space loss, from local weights.

Weights file (one safetensors file; nothing is downloaded):
    features.{i}.weight, features.{i}.bias   torchvision's vgg16().features convolutions,
                                             i in 0, 2, 5, 7, 10, 12, 14, 17, 19, 21, 24, 26, 28
    lin{k}.model.1.weight                    (1, C_k, 1, 1) LPIPS linear heads, k = 0..4,
                                             C = 64, 128, 256, 512, 512 (the `lpips` package's
                                             vgg.pth keys, unchanged)
The scaling layer (shift/scale of the [-1, 1] input) is LPIPS's fixed constants.

Following the paper, the loss is LPIPS(mask * pred, mask * target): pixels outside the mask are
black in both images and so never differ.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from stages.model.vgg import LPIPS_TAP_CHANNELS, LPIPS_TAPS, VGG16Features

_SHIFT = (-0.030, -0.088, -0.188)
_SCALE = (0.458, 0.448, 0.450)


class _LinearHead(nn.Module):
    """A 1x1 convolution to one channel, named like the lpips package (`model.1.weight`)."""

    def __init__(self, channels: int):
        super().__init__()
        self.model = nn.Sequential(nn.Identity(), nn.Conv2d(channels, 1, 1, bias=False))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.model(x)


class LPIPS(nn.Module):
    """Masked LPIPS distance, frozen. Build with `LPIPS.from_safetensors(path)`.

    forward: pred, target (B, 3, H, W) float in [0, 1], mask (B, 1, H, W) {0, 1}
             -> scalar, the batch mean distance (0 for identical masked images)
    """

    def __init__(self) -> None:
        super().__init__()
        self.features = VGG16Features()
        for k, channels in enumerate(LPIPS_TAP_CHANNELS):
            self.add_module(f"lin{k}", _LinearHead(channels))
        self.register_buffer("shift", torch.tensor(_SHIFT)[None, :, None, None], persistent=False)
        self.register_buffer("scale", torch.tensor(_SCALE)[None, :, None, None], persistent=False)

    @classmethod
    def from_safetensors(cls, path: str | Path) -> LPIPS:
        """Load the file layout of the module docstring; every key must be present."""
        from safetensors.torch import load_file

        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(
                f"no LPIPS weights at {path}: see stages/model/lpips.py for the file layout, or "
                "use the default structural image loss"
            )
        model = cls()
        tensors = load_file(str(path))
        missing = sorted(set(model.state_dict()) - set(tensors))
        if missing:
            raise ValueError(
                f"{path} lacks {len(missing)} LPIPS keys, e.g. {missing[0]!r}: expected "
                "'features.<i>.weight/bias' (torchvision vgg16) and 'lin<k>.model.1.weight'"
            )
        model.load_state_dict({k: tensors[k] for k in model.state_dict()})
        return model.eval().requires_grad_(False)

    def forward(self, pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        if pred.shape != target.shape or pred.ndim != 4 or pred.shape[1] != 3:
            raise ValueError(
                f"pred and target must both be (B, 3, H, W), got {tuple(pred.shape)}, "
                f"{tuple(target.shape)}"
            )
        both = torch.cat([pred * mask, target * mask])
        taps = self.features.taps((2.0 * both - 1.0 - self.shift) / self.scale, LPIPS_TAPS)
        distance = pred.new_zeros(pred.shape[0])
        for k, feats in enumerate(taps):
            unit = feats / (feats.square().sum(dim=1, keepdim=True).sqrt() + 1e-10)
            p, t = unit.chunk(2)
            head = getattr(self, f"lin{k}")
            distance = distance + head((p - t).square()).mean(dim=(1, 2, 3))
        return distance.mean()
