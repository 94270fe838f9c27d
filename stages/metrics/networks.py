"""Metrics that need a pretrained network: FID, CMMD, LPIPS and DreamSim, from local ONNX files.

No network ships with the project and nothing is downloaded: the user exports each network to ONNX
(with its own weights) and names the file. Without the file a metric reports
`NetworkMetric(available=False, reason=...)`, serialised as `{"available": false, "reason": ...}`.

File contracts (all networks):
- Inputs are float32 NCHW (N, 3, H, W), RGB, **sRGB-encoded values in [0, 1]**. This module
  converts the pipeline's linear colours to sRGB (uint8 images are taken as sRGB already) and
  resizes to the input's H x W when the file fixes them (e.g. 299 for Inception, 224 for CLIP /
  DreamSim); with dynamic H, W the images go in at their own size and must share it. Any other
  normalisation the network expects (ImageNet mean/std, [-1, 1] for LPIPS) belongs *inside* the
  exported graph, e.g. `forward(x): return net(2 * x - 1)`.
- The batch axis may be dynamic (batches of `batch_size`) or fixed (that size, padded at the end).
- Feature extractor (FID) and image embedder (CMMD): one input, first output (N, D) or (N, D, 1, 1)
  features.
- Distance networks (LPIPS, DreamSim): two inputs, image x then image y, first output (N,),
  (N, 1) or (N, 1, 1, 1): one distance per pair.

Definitions:
- FID (Heusel et al. 2017): the Frechet distance between Gaussians fitted to the two feature sets,
  |mu_a - mu_b|^2 + Tr(S_a + S_b - 2 (S_a S_b)^(1/2)).
- CMMD (Jayasumana et al. 2024): the squared maximum mean discrepancy between L2-normalised
  embeddings with a Gaussian RBF kernel, exp(-|x - y|^2 / (2 sigma^2)), sigma = 10, scaled by
  1000, in the biased (V-statistic) form of the reference implementation.
- LPIPS (Zhang et al. 2018) and DreamSim (Fu et al. 2023): the mean network distance over pairs.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy import linalg

from stages.io.images import linear_to_srgb

_INPUT_HINT = "export the network with inputs (N, 3, H, W) float32, sRGB in [0, 1]"


@dataclass(frozen=True)
class NetworkMetric:
    """One network metric's outcome: a value, or why it is unavailable."""

    name: str  # "fid" | "cmmd" | "lpips" | "dreamsim"
    available: bool
    value: float | None = None  # the metric (lower is better) when available
    reason: str | None = None  # why not, when unavailable
    model: str | None = None  # the ONNX file's name when available

    def as_dict(self) -> dict[str, object]:
        """The JSON record for metrics.json."""
        if not self.available:
            return {"available": False, "reason": self.reason}
        return {"available": True, "value": self.value, "model": self.model}


def fid(
    model_path: str | os.PathLike | None,
    images_a: Sequence[np.ndarray],
    images_b: Sequence[np.ndarray],
    *,
    batch_size: int = 16,
) -> NetworkMetric:
    """Frechet distance between feature sets of two image sets (FID).

    model_path : ONNX feature extractor (see the module docstring), or None
    images_*   : (N, H, W, 3) linear float in [0, 1] or uint8 sRGB; N >= 2 per set
    """
    return _set_metric("fid", model_path, images_a, images_b, batch_size, frechet_distance)


def cmmd(
    model_path: str | os.PathLike | None,
    images_a: Sequence[np.ndarray],
    images_b: Sequence[np.ndarray],
    *,
    batch_size: int = 16,
) -> NetworkMetric:
    """MMD with a Gaussian RBF kernel between image embeddings of two sets (CMMD).

    model_path : ONNX image embedder (e.g. CLIP's image tower; see the module docstring), or None
    images_*   : (N, H, W, 3) linear float in [0, 1] or uint8 sRGB; N >= 2 per set
    """

    def distance(x: np.ndarray, y: np.ndarray) -> float:
        return mmd_rbf(_unit_rows(x), _unit_rows(y))

    return _set_metric("cmmd", model_path, images_a, images_b, batch_size, distance)


def lpips(
    model_path: str | os.PathLike | None,
    images_a: Sequence[np.ndarray],
    images_b: Sequence[np.ndarray],
    masks: Sequence[np.ndarray] | None = None,
    *,
    batch_size: int = 16,
) -> NetworkMetric:
    """Mean LPIPS over image pairs; with masks, over the masked images (I_alpha * I, as the
    paper's image-space loss), so only mask pixels differ.

    model_path : ONNX distance network taking (x, y) in [0, 1] (see the module docstring), or None
    images_*   : (N, H, W, 3) paired images, linear float in [0, 1] or uint8 sRGB
    masks      : (N, H, W) bool, or None
    """
    if masks is not None:
        masks = np.asarray(masks)
        images_a = _apply_masks(images_a, masks, "images_a")
        images_b = _apply_masks(images_b, masks, "images_b")
    return _paired_metric("lpips", model_path, images_a, images_b, batch_size)


def dreamsim(
    model_path: str | os.PathLike | None,
    images_a: Sequence[np.ndarray],
    images_b: Sequence[np.ndarray],
    *,
    batch_size: int = 16,
) -> NetworkMetric:
    """Mean DreamSim distance over image pairs (e.g. a render against the reference view).

    model_path : ONNX distance network taking (x, y) at 224 px in [0, 1], or None
    images_*   : (N, H, W, 3) paired images, linear float in [0, 1] or uint8 sRGB
    """
    return _paired_metric("dreamsim", model_path, images_a, images_b, batch_size)


def frechet_distance(features_a: np.ndarray, features_b: np.ndarray) -> float:
    """Frechet distance between Gaussians fitted to two feature sets.

    features_* : (N, D) float with N >= 2 (the sets may differ in size)
    """
    a, b = np.asarray(features_a, np.float64), np.asarray(features_b, np.float64)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1] or len(a) < 2 or len(b) < 2:
        raise ValueError(
            f"feature sets must be (N, D) and (M, D) with N, M >= 2, got {a.shape} and {b.shape}"
        )
    mu_a, mu_b = a.mean(axis=0), b.mean(axis=0)
    cov_a, cov_b = np.atleast_2d(np.cov(a, rowvar=False)), np.atleast_2d(np.cov(b, rowvar=False))
    root = linalg.sqrtm(cov_a @ cov_b)
    if not np.isfinite(root).all():
        # Singular covariances (fewer samples than dimensions): offset as pytorch-fid does.
        offset = 1e-6 * np.eye(len(cov_a))
        root = linalg.sqrtm((cov_a + offset) @ (cov_b + offset))
    root = np.real(root)
    return float(
        np.sum((mu_a - mu_b) ** 2) + np.trace(cov_a) + np.trace(cov_b) - 2 * np.trace(root)
    )


def mmd_rbf(x: np.ndarray, y: np.ndarray, *, sigma: float = 10.0, scale: float = 1000.0) -> float:
    """Squared MMD with kernel exp(-|x - y|^2 / (2 sigma^2)), biased estimator, times `scale`.

    x : (N, D) float, y : (M, D) float
    """
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if x.ndim != 2 or y.ndim != 2 or x.shape[1] != y.shape[1] or not len(x) or not len(y):
        raise ValueError(f"embeddings must be (N, D) and (M, D), got {x.shape} and {y.shape}")
    gamma = 1.0 / (2.0 * sigma**2)

    def mean_kernel(p: np.ndarray, q: np.ndarray) -> float:
        sq = (p * p).sum(1)[:, None] + (q * q).sum(1)[None, :] - 2.0 * p @ q.T
        return float(np.mean(np.exp(-gamma * np.maximum(sq, 0.0))))

    return scale * (mean_kernel(x, x) + mean_kernel(y, y) - 2.0 * mean_kernel(x, y))


def run_onnx(
    model_path: str | os.PathLike, *inputs: Sequence[np.ndarray], batch_size: int = 16
) -> np.ndarray:
    """Run an ONNX image network over paired image sets, in batches.

    model_path : ONNX file with one input per image set (contract in the module docstring)
    inputs     : image sets of equal length N, each (N, H, W, 3) linear float or uint8 sRGB
    Returns the first output for all N images, stacked: (N, ...) float64.
    """
    session = _session(Path(model_path))
    specs = session.get_inputs()
    if len(specs) != len(inputs):
        raise ValueError(
            f"{Path(model_path).name} takes {len(specs)} inputs, this metric passes "
            f"{len(inputs)}: feature networks take one image batch, distance networks two"
        )
    n = {len(images) for images in inputs}
    if len(n) != 1 or n == {0}:
        raise ValueError(f"image sets must be non-empty and of one length, got {sorted(n)}")
    n = n.pop()
    shape = specs[0].shape
    if len(shape) != 4 or shape[1] not in (3, "3"):
        raise ValueError(f"{Path(model_path).name} input is {shape}: {_INPUT_HINT}")
    fixed_batch = shape[0] if isinstance(shape[0], int) else None
    size = (shape[2], shape[3]) if all(isinstance(s, int) for s in shape[2:]) else None
    step = fixed_batch or batch_size

    outputs = []
    for start in range(0, n, step):
        feeds = {}
        for spec, images in zip(specs, inputs, strict=True):
            batch = _to_network(images[start : start + step], size)
            if fixed_batch and len(batch) < fixed_batch:  # pad the last batch, trimmed below
                batch = np.concatenate([batch, np.repeat(batch[-1:], fixed_batch - len(batch), 0)])
            feeds[spec.name] = batch
        out = np.asarray(session.run(None, feeds)[0], dtype=np.float64)
        outputs.append(out[: min(step, n - start)])
    return np.concatenate(outputs)


def _set_metric(
    name: str,
    model_path: str | os.PathLike | None,
    images_a: Sequence[np.ndarray],
    images_b: Sequence[np.ndarray],
    batch_size: int,
    distance: Callable[[np.ndarray, np.ndarray], float],
) -> NetworkMetric:
    """A distance between the feature distributions of two image sets."""
    missing = _unavailable(name, model_path)
    if missing is not None:
        return missing
    features = [
        run_onnx(model_path, images, batch_size=batch_size) for images in (images_a, images_b)
    ]
    features = [f.reshape(len(f), -1) for f in features]
    return NetworkMetric(name, True, value=distance(*features), model=Path(model_path).name)


def _paired_metric(
    name: str,
    model_path: str | os.PathLike | None,
    images_a: Sequence[np.ndarray],
    images_b: Sequence[np.ndarray],
    batch_size: int,
) -> NetworkMetric:
    """The mean of a distance network over image pairs."""
    missing = _unavailable(name, model_path)
    if missing is not None:
        return missing
    if len(images_a) != len(images_b):
        raise ValueError(f"{name} compares pairs: got {len(images_a)} and {len(images_b)} images")
    distances = run_onnx(model_path, images_a, images_b, batch_size=batch_size)
    if distances.size != len(images_a):
        raise ValueError(
            f"{Path(model_path).name} returned {distances.shape} for {len(images_a)} pairs: a "
            "distance network must output one value per pair, (N,) or (N, 1, 1, 1)"
        )
    return NetworkMetric(name, True, value=float(distances.mean()), model=Path(model_path).name)


def _unavailable(name: str, model_path: str | os.PathLike | None) -> NetworkMetric | None:
    """The unavailable result when the network cannot run here, else None."""
    if model_path is None:
        reason = f"no {name} network configured: pass the path of a local ONNX file"
    elif not Path(model_path).is_file():
        reason = f"{name} network {model_path} not found"
    else:
        try:
            import onnxruntime  # noqa: F401
        except ImportError:
            reason = "onnxruntime is not installed: pip install onnxruntime"
        else:
            return None
    return NetworkMetric(name, False, reason=reason)


def _session(model_path: Path):
    """An onnxruntime session on the best available provider (CUDA when present, else CPU)."""
    import onnxruntime as ort

    wanted = ("CUDAExecutionProvider", "CPUExecutionProvider")
    providers = [p for p in ort.get_available_providers() if p in wanted]
    try:
        return ort.InferenceSession(str(model_path), providers=providers)
    except Exception as error:  # onnxruntime raises its own exception types
        raise ValueError(f"onnxruntime cannot load {model_path}: {error}") from error


def _to_network(images: Sequence[np.ndarray], size: tuple[int, int] | None) -> np.ndarray:
    """(n, H, W, 3) linear float or uint8 sRGB -> (n, 3, h, w) float32 sRGB in [0, 1], resized to
    `size` = (h, w) when given."""
    batch = []
    for image in images:
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"network inputs must be (H, W, 3) RGB images, got {image.shape}")
        if image.dtype == np.uint8:
            srgb = image.astype(np.float32) / 255.0
        else:
            srgb = linear_to_srgb(image).astype(np.float32)
        if size is not None and srgb.shape[:2] != size:
            shrink = size[0] < srgb.shape[0] or size[1] < srgb.shape[1]
            interpolation = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
            srgb = cv2.resize(srgb, (size[1], size[0]), interpolation=interpolation)
        batch.append(srgb.transpose(2, 0, 1))
    if len({b.shape for b in batch}) != 1:
        raise ValueError(
            "images of different sizes need a network with a fixed input size; resize them first"
        )
    return np.stack(batch)


def _apply_masks(images: Sequence[np.ndarray], masks: np.ndarray, name: str) -> np.ndarray:
    """(N, H, W, 3) images times (N, H, W) bool masks (zero outside), keeping the dtype."""
    images = np.asarray(images)
    if masks.shape != images.shape[:3] or masks.dtype != bool:
        raise ValueError(
            f"masks must be (N, H, W) = {images.shape[:3]} bool to match {name}, "
            f"got {masks.shape} {masks.dtype}"
        )
    return images * masks[..., None].astype(images.dtype)


def _unit_rows(x: np.ndarray) -> np.ndarray:
    """(N, D) rows scaled to unit length (zero rows stay zero)."""
    norm = np.linalg.norm(x, axis=1, keepdims=True)
    return np.divide(x, norm, out=np.zeros_like(x), where=norm > 0)
