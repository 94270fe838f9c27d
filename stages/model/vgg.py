"""VGG16 convolutional features in plain torch (torchvision's CPU build is unusable here).

`VGG16Features` is an `nn.Sequential` laid out exactly like torchvision's `vgg16().features`
(31 modules: convolutions at indices 0, 2, 5, 7, 10, 12, 14, 17, 19, 21, 24, 26, 28, ReLUs after
each, max-pools at 4, 9, 16, 23, 30), so a safetensors file holding torchvision's weights under
the keys `features.{i}.weight` / `features.{i}.bias` loads unchanged. Inputs are whatever
normalisation the weights were trained with (torchvision: ImageNet mean/std on [0, 1] RGB; LPIPS
applies its own scaling layer, see `lpips.py`).
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

# (index in the Sequential, in channels, out channels) of the 13 convolutions
VGG16_CONVS = (
    (0, 3, 64), (2, 64, 64),
    (5, 64, 128), (7, 128, 128),
    (10, 128, 256), (12, 256, 256), (14, 256, 256),
    (17, 256, 512), (19, 512, 512), (21, 512, 512),
    (24, 512, 512), (26, 512, 512), (28, 512, 512),
)  # fmt: skip
VGG16_POOLS = (4, 9, 16, 23, 30)
# indices of relu1_2, relu2_2, relu3_3, relu4_3, relu5_3: the layers LPIPS compares
LPIPS_TAPS = (3, 8, 15, 22, 29)
LPIPS_TAP_CHANNELS = (64, 128, 256, 512, 512)


class VGG16Features(nn.Sequential):
    """torchvision's `vgg16().features` layout (see the module docstring).

    forward(x) runs all 31 layers; `taps(x, indices)` returns the outputs after the given
    layer indices. x : (B, 3, H, W) float.
    """

    def __init__(self) -> None:
        convs = {i: (c_in, c_out) for i, c_in, c_out in VGG16_CONVS}
        layers: list[nn.Module] = []
        for i in range(31):
            if i in convs:
                layers.append(nn.Conv2d(*convs[i], kernel_size=3, padding=1))
            elif i in VGG16_POOLS:
                layers.append(nn.MaxPool2d(2, 2))
            else:
                layers.append(nn.ReLU())
        super().__init__(*layers)

    def taps(self, x: torch.Tensor, indices: tuple[int, ...] = LPIPS_TAPS) -> list[torch.Tensor]:
        """Outputs after the layers `indices` (ascending), computing no layer past the last."""
        wanted, last, out = set(indices), max(indices), []
        for i, layer in enumerate(self):
            x = layer(x)
            if i in wanted:
                out.append(x)
            if i == last:
                break
        return out


def load_vgg16_features(path: str | Path) -> VGG16Features:
    """VGG16 features with weights from a local safetensors file with torchvision's key names
    (`features.{i}.weight`, `features.{i}.bias`; other keys, e.g. LPIPS heads, are ignored)."""
    from safetensors.torch import load_file

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"no VGG16 weights at {path}: save torchvision's vgg16().features state dict with "
            "safetensors under keys 'features.<i>.weight' / 'features.<i>.bias'"
        )
    tensors = load_file(str(path))
    prefix = "features."
    model = VGG16Features()
    state = {k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)}
    missing = sorted(set(model.state_dict()) - set(state))
    if missing:
        raise ValueError(
            f"{path} lacks {len(missing)} VGG16 keys, e.g. {prefix + missing[0]!r}: expected "
            "torchvision's vgg16().features names prefixed with 'features.'"
        )
    model.load_state_dict(state)
    return model.eval().requires_grad_(False)
