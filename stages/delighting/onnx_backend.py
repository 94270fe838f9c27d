"""De-lighting with a user's intrinsic-decomposition network, through onnxruntime.

Model contract (tensor names are how the backend finds them):

inputs
  rgb      (1, 3, H, W) float32 in [0, 1], the lit view, sRGB-encoded (or linear when the
           delighter is built with encoding="linear"); required
  normals  (1, 3, H, W) float32 in [-1, 1], camera-frame unit normals (OpenGL: +x right, +y up,
           +z towards the camera), zero off the object; optional, fed when the model has it
outputs
  albedo    (1, 3, H, W) float32 in [0, 1], same encoding as rgb; required
  roughness (1, 1, H, W) float32 in [0, 1]; optional
  metallic  (1, 1, H, W) float32 in [0, 1]; optional

H and W may be fixed in the model or dynamic; a fixed size must match the views. Any other
input is an error (the backend cannot invent it); other outputs are ignored. Off the object mask
every output is set to 0, and the confidence is the mask (the model reports none).
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np
import onnxruntime

from stages.delighting import DelitView
from stages.io.images import linear_to_srgb, srgb_to_linear

_INPUTS = ("rgb", "normals")
_OUTPUTS = ("albedo", "roughness", "metallic")


class OnnxDelighter:
    """An ONNX intrinsic-decomposition model behind the de-lighting call shape
    `(image, normals, mask) -> DelitView`."""

    def __init__(
        self,
        model_path: Path,
        *,
        encoding: Literal["srgb", "linear"] = "srgb",
        providers: tuple[str, ...] = ("CPUExecutionProvider",),
    ) -> None:
        """model_path : .onnx file following the module's contract
        encoding   : colour encoding of the model's rgb input and albedo output
        providers  : onnxruntime execution providers, in order of preference"""
        model_path = Path(model_path)
        if encoding not in ("srgb", "linear"):
            raise ValueError(f"encoding must be 'srgb' or 'linear', got {encoding!r}")
        if not model_path.is_file():
            raise FileNotFoundError(f"ONNX de-lighting model {model_path} does not exist")
        self.encoding = encoding
        self.session = onnxruntime.InferenceSession(str(model_path), providers=list(providers))
        inputs = {i.name: i for i in self.session.get_inputs()}
        outputs = [o.name for o in self.session.get_outputs()]
        extra = sorted(set(inputs) - set(_INPUTS))
        if "rgb" not in inputs or extra:
            raise ValueError(
                f"{model_path.name} has inputs {sorted(inputs)}; the contract is 'rgb' (required) "
                f"and 'normals' (optional), nothing else: rename the model's inputs on export"
            )
        if "albedo" not in outputs:
            raise ValueError(
                f"{model_path.name} has outputs {outputs}; the contract needs 'albedo' (and "
                f"optionally 'roughness', 'metallic'): rename the model's outputs on export"
            )
        self.inputs = {name: list(arg.shape) for name, arg in inputs.items()}
        self.outputs = [name for name in _OUTPUTS if name in outputs]

    def __call__(self, image: np.ndarray, normals: np.ndarray, mask: np.ndarray) -> DelitView:
        """De-light one view.

        image   : (H, W, 3) float linear RGB in [0, 1]
        normals : (H, W, 3) float camera-frame unit normals (used when the model takes them)
        mask    : (H, W) bool object pixels
        returns DelitView with albedo, confidence (= mask) and roughness / metallic when the
                model outputs them
        """
        image = np.asarray(image, dtype=np.float32)
        normals = np.asarray(normals, dtype=np.float32)
        mask = np.asarray(mask, dtype=bool)
        if image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"image must be (H, W, 3) linear RGB, got {image.shape}")
        if normals.shape != image.shape:
            raise ValueError(f"normals must match the image, {image.shape}, got {normals.shape}")
        if mask.shape != image.shape[:2]:
            raise ValueError(f"mask must be (H, W) = {image.shape[:2]}, got {mask.shape}")
        h, w = mask.shape
        for name, shape in self.inputs.items():
            fixed = [d for d in shape[2:] if isinstance(d, int)]
            if len(fixed) == 2 and tuple(fixed) != (h, w):
                raise ValueError(
                    f"model input {name!r} is fixed at {fixed[1]}x{fixed[0]}, the view is {w}x{h}"
                    f" (width x height): render views at that size or export with dynamic axes"
                )

        rgb = np.clip(image, 0.0, 1.0)
        rgb = linear_to_srgb(rgb) if self.encoding == "srgb" else rgb
        feed = {"rgb": _nchw(rgb)}
        if "normals" in self.inputs:
            feed["normals"] = _nchw(np.where(mask[..., None], normals, 0.0))
        results = dict(zip(self.outputs, self.session.run(self.outputs, feed), strict=True))

        albedo = np.clip(_hwc(results["albedo"], 3, "albedo", (h, w)), 0.0, 1.0)
        albedo = srgb_to_linear(albedo) if self.encoding == "srgb" else albedo
        maps = {
            name: np.where(mask, _hwc(results[name], 1, name, (h, w))[..., 0], 0.0)
            for name in ("roughness", "metallic")
            if name in results
        }
        return DelitView(
            albedo=np.where(mask[..., None], albedo, 0.0).astype(np.float32),
            confidence=mask.astype(np.float32),
            valid=bool(mask.any()),
            roughness=_clip01(maps.get("roughness")),
            metallic=_clip01(maps.get("metallic")),
        )


def _nchw(hwc: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(hwc.transpose(2, 0, 1)[None], dtype=np.float32)


def _hwc(nchw: np.ndarray, channels: int, name: str, size: tuple[int, int]) -> np.ndarray:
    expected = (1, channels, *size)
    if nchw.shape != expected:
        raise ValueError(f"model output {name!r} must be {expected}, got {nchw.shape}")
    return nchw[0].transpose(1, 2, 0)


def _clip01(values: np.ndarray | None) -> np.ndarray | None:
    return None if values is None else np.clip(values, 0.0, 1.0).astype(np.float32)
