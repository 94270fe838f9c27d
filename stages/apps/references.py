"""Reference selection (paper 4.1): which brush patches go into a batch with given targets.

Geometry decides: references are ranked by nearest-neighbour feature matching (NNFM, Zhang et al.
2022, "ARF") between local descriptors of the targets' normal renders and of the brush's. Every
target descriptor votes for the reference holding its nearest neighbour; references are taken by
votes, ties (and references without votes) by their mean nearest-neighbour distance. Before
matching, references whose mean known colour is far from every target's known colour are
dropped (colour mismatch filter), unless that would leave too few.

Two descriptors, one signature `(normals (B, H, W, 3), coverage (B, H, W)) -> Features`:
- `normal_statistics` (default, no network): at a grid of locations, the coverage-weighted mean
  and standard deviation of the camera-frame normals over windows of H/16, H/8 and H/4 pixels
  (orientation, and bumpiness at three scales);
- `VGGDescriptor`: VGG16 relu3_3 features of the normal render shown as an image (the paper's
  choice), when VGG weights are on disk (`stages.model.vgg.load_vgg16_features`).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import TYPE_CHECKING, NamedTuple

import cv2
import numpy as np

if TYPE_CHECKING:
    from stages.model.vgg import VGG16Features

# relu3_3 of torchvision's VGG16 layout: stride 4, 256 channels
_VGG_TAP = 15
_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)
# Target descriptors matched per batch at most (an even stride subsamples beyond that).
_MAX_TARGET_FEATURES = 2048


class Features(NamedTuple):
    """Local descriptors of B patches at L locations each.

    vectors : (B, L, D) float32
    valid   : (B, L) bool, the location lies on the surface (enough coverage)
    """

    vectors: np.ndarray
    valid: np.ndarray


Descriptor = Callable[[np.ndarray, np.ndarray], Features]
"""(normals (B, H, W, 3) camera frame, coverage (B, H, W) {0, 1}) -> Features."""


def normal_statistics(normals: np.ndarray, coverage: np.ndarray, grid: int = 8) -> Features:
    """Multi-scale local normal statistics on a grid x grid of locations per patch.

    normals  : (B, H, W, 3) float camera-frame unit normals, 0 off the surface
    coverage : (B, H, W) float {0, 1}
    returns  : vectors (B, grid^2, 18) = per window size (H/16, H/8, H/4, at least 1 px) the mean
               normal (3) and its per-axis standard deviation (3); valid where at least half of
               the largest window is covered
    """
    n, cov = _check_normals(normals, coverage)
    b, h, w = cov.shape
    rows = ((np.arange(grid) + 0.5) * h / grid).astype(np.int64)
    cols = ((np.arange(grid) + 0.5) * w / grid).astype(np.int64)
    parts = []
    for window in (max(1, h // 16), max(1, h // 8), max(1, h // 4)):
        mass = np.stack([_box(cov[i], window) for i in range(b)])  # (B, H, W)
        safe = np.maximum(mass, 1e-6)[..., None]
        first = np.stack([_box(n[i] * cov[i][..., None], window) for i in range(b)]) / safe
        second = np.stack([_box(n[i] ** 2 * cov[i][..., None], window) for i in range(b)]) / safe
        std = np.sqrt(np.maximum(second - first**2, 0.0))
        parts.append(np.concatenate([first, std], axis=3)[:, rows][:, :, cols])
    # `mass` is now that of the largest window
    vectors = np.concatenate(parts, axis=3).reshape(b, grid * grid, -1)
    valid = (mass[:, rows][:, :, cols] >= 0.5).reshape(b, grid * grid)
    return Features(vectors.astype(np.float32), valid)


class VGGDescriptor:
    """VGG16 relu3_3 features of normal renders, unit-normalised (Euclidean = cosine distance).

    vgg    : `stages.model.vgg.load_vgg16_features(path)` (torchvision's ImageNet weights)
    device : torch device to run it on
    The normal render is shown as the image (n + 1) / 2 (grey off the surface) with ImageNet
    normalisation; a location is valid where the coverage pooled to the feature grid is >= 0.5.
    """

    def __init__(self, vgg: VGG16Features, device: str = "cpu") -> None:
        self.vgg = vgg.to(device).eval()
        self.device = device

    def __call__(self, normals: np.ndarray, coverage: np.ndarray) -> Features:
        import torch
        import torch.nn.functional as F

        n, cov = _check_normals(normals, coverage)
        image = np.where(cov[..., None] > 0, (n + 1.0) / 2.0, 0.5).astype(np.float32)
        image = (image - np.float32(_IMAGENET_MEAN)) / np.float32(_IMAGENET_STD)
        x = torch.from_numpy(np.ascontiguousarray(image.transpose(0, 3, 1, 2))).to(self.device)
        with torch.no_grad():
            features = self.vgg.taps(x, (_VGG_TAP,))[0]  # (B, 256, H/4, W/4)
            features = F.normalize(features, dim=1)
            pooled = F.adaptive_avg_pool2d(torch.from_numpy(cov[:, None]), features.shape[-2:])
        b, d = features.shape[:2]
        vectors = features.reshape(b, d, -1).transpose(1, 2).cpu().numpy()
        return Features(vectors.astype(np.float32), pooled.reshape(b, -1).numpy() >= 0.5)


def make_descriptor(vgg_weights: str | os.PathLike | None, device: str = "cpu") -> Descriptor:
    """`VGGDescriptor` with the weights file when one is named, else `normal_statistics`."""
    if vgg_weights is None:
        return normal_statistics
    from stages.model.vgg import load_vgg16_features

    return VGGDescriptor(load_vgg16_features(vgg_weights), device)


def select_references(
    targets: Features,
    references: Features,
    count: int,
    target_colours: np.ndarray | None = None,
    reference_colours: np.ndarray | None = None,
    max_colour_distance: float = 0.25,
) -> np.ndarray:
    """Choose `count` references for a batch of targets.

    targets, references : descriptors of the B targets and of the N brush patches
    count               : references wanted (all N come back, ranked, when N <= count)
    target_colours      : (B, 3) float linear mean known colour per target, NaN where a target
                          has no known pixel; None: no colour filter
    reference_colours   : (N, 3) float linear mean known colour per reference
    max_colour_distance : largest Euclidean RGB distance between a reference and its closest
                          target colour; farther references are dropped while `count` others
                          remain (otherwise the `count` closest are kept)
    returns (min(count, N),) int64 reference indices, best first
    """
    n_refs = references.vectors.shape[0]
    if count < 1:
        raise ValueError(f"count must be >= 1 reference, got {count}")
    if targets.vectors.shape[2] != references.vectors.shape[2]:
        raise ValueError(
            f"target and reference descriptors differ in size ({targets.vectors.shape[2]} vs "
            f"{references.vectors.shape[2]}): describe both with the same descriptor"
        )
    # 1. Colour mismatch filter.
    candidates = np.arange(n_refs)
    if target_colours is not None and reference_colours is not None:
        tc = np.asarray(target_colours, dtype=np.float64).reshape(-1, 3)
        rc = np.asarray(reference_colours, dtype=np.float64)
        if rc.shape != (n_refs, 3):
            raise ValueError(f"reference_colours must be (N, 3) = ({n_refs}, 3), got {rc.shape}")
        tc = tc[np.isfinite(tc).all(axis=1)]
        if len(tc):
            distance = np.linalg.norm(rc[:, None] - tc[None], axis=2).min(axis=1)
            distance = np.where(np.isfinite(distance), distance, np.inf)
            close = np.flatnonzero(distance <= max_colour_distance)
            if len(close) >= count:
                candidates = close
            else:
                candidates = np.argsort(distance, kind="stable")[:count]
    # 2. NNFM votes and mean nearest-neighbour distances.
    import torch

    t = targets.vectors[targets.valid].astype(np.float32)
    if len(t) > _MAX_TARGET_FEATURES:
        t = t[:: -(-len(t) // _MAX_TARGET_FEATURES)]
    r = references.vectors[candidates].astype(np.float32)  # (C, L, D)
    r_valid = references.valid[candidates]
    c, l_, _ = r.shape
    if len(t) == 0 or not r_valid.any():
        return candidates[:count].astype(np.int64)
    flat = r.reshape(c * l_, -1)
    # (nT, C L) squared distances, in place (the matrix is large); invalid locations at inf
    d2 = 2.0 * t @ flat.T
    np.subtract((t**2).sum(1)[:, None], d2, out=d2)
    d2 += np.where(r_valid.reshape(-1), (flat**2).sum(1), np.float32(np.inf))[None]
    # (nT, C) nearest descriptor within each reference (torch's min: threaded, exact)
    per_ref = torch.from_numpy(d2).view(len(t), c, l_).amin(dim=2).numpy()
    votes = np.bincount(per_ref.argmin(axis=1), minlength=c)
    mean_distance = np.where(np.isfinite(per_ref), per_ref, 1e30).mean(axis=0)
    order = np.lexsort((mean_distance, -votes))
    return candidates[order[:count]].astype(np.int64)


def mean_known_colours(colour: np.ndarray, known: np.ndarray) -> np.ndarray:
    """(B, 3) float64 mean colour over each patch's known pixels, NaN for a patch with none.

    colour : (B, H, W, 3) float; known : (B, H, W) {0, 1}
    """
    k = np.asarray(known, dtype=np.float64)
    total = (np.asarray(colour, dtype=np.float64) * k[..., None]).sum(axis=(1, 2))
    count = k.sum(axis=(1, 2))[:, None]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / count, np.nan)


def _check_normals(normals: np.ndarray, coverage: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = np.asarray(normals, dtype=np.float32)
    cov = np.asarray(coverage, dtype=np.float32)
    if n.ndim != 4 or n.shape[3] != 3 or cov.shape != n.shape[:3]:
        raise ValueError(
            f"normals must be (B, H, W, 3) and coverage (B, H, W), got {n.shape} and {cov.shape}"
        )
    return n, cov


def _box(image: np.ndarray, window: int) -> np.ndarray:
    """Mean over a window x window box (zero outside the image), same shape."""
    return cv2.boxFilter(image, -1, (window, window), borderType=cv2.BORDER_CONSTANT)
