"""Sliced Wasserstein distance between the patch distributions of two image sets.

The network-free analogue of FID / CMMD in the evaluation: it compares *distributions* of local
texture, so a completion is scored on whether its patches look like the reference's patches, not
on matching them pixel for pixel. After Karras, Aila, Laine and Lehtinen, "Progressive growing of
GANs" (ICLR 2018, the SWD metric), built on Rabin, Peyre, Delon and Bernot, "Wasserstein barycenter
and its application to texture mixing" (SSVM 2011, the sliced distance):

1. Each image becomes a Laplacian pyramid (Burt-Adelson, OpenCV's 5-tap pyrDown / pyrUp): `levels`
   bands, finest first, the last being the Gaussian low-pass residual.
2. At every level, up to `patches_per_image` patches of `patch_size` x `patch_size` pixels are
   drawn per image at random valid positions; a patch is valid when no pixel outside the image's
   mask influenced any of its values (the mask is eroded by each level's filter footprint).
3. Patch descriptors (patch_size^2 * C values) are normalised per channel with the mean and
   standard deviation pooled over *both* sets at that level. (Karras et al. normalise each set by
   its own statistics, which hides a loss of contrast such as blur; pooling keeps the measure
   symmetric without that blind spot.)
4. The distance at a level is the mean over `n_projections` random unit directions of the 1-D
   Wasserstein-1 distance between the projected descriptor sets (sorted projections compared at
   common quantiles, so the sets may differ in size). The result averages the valid levels.

Values are in units of the pooled standard deviation (Karras et al. report them x 1e3).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import NamedTuple

import cv2
import numpy as np


class SwdResult(NamedTuple):
    """Sliced Wasserstein distance between two image sets, overall and per pyramid level."""

    distance: float  # mean of per_level over valid levels; NaN when no level is valid
    per_level: np.ndarray  # (L,) float64, finest level first; NaN where not valid
    valid: np.ndarray  # (L,) bool: both sets had at least min_patches patches at that level
    n_patches: np.ndarray  # (L, 2) int64: patches drawn from set a and set b per level


def swd(
    images_a: Sequence[np.ndarray],
    images_b: Sequence[np.ndarray],
    masks_a: Sequence[np.ndarray] | None = None,
    masks_b: Sequence[np.ndarray] | None = None,
    *,
    rng: np.random.Generator,
    levels: int = 4,
    patch_size: int = 7,
    patches_per_image: int = 128,
    n_projections: int = 256,
    min_patches: int = 16,
) -> SwdResult:
    """Sliced Wasserstein distance between the Laplacian-pyramid patches of two image sets.

    images_a, images_b : sequences of (H, W, C) float images (linear colour in [0, 1]), or
                         (N, H, W, C) arrays; sizes may differ between images, C may not
    masks_a, masks_b   : matching sequences of (H, W) bool marking pixels whose patches count, or
                         None for whole images
    rng                : draws patch positions and projection directions
    levels             : pyramid levels (the coarsest must still hold one patch)
    patch_size         : odd patch side in pixels at every level
    patches_per_image  : patches drawn per image and level (fewer where fewer positions are valid)
    n_projections      : random directions per level
    min_patches        : a level counts only when each set yields at least this many patches
    """
    if patch_size < 1 or patch_size % 2 == 0:
        raise ValueError(f"patch_size must be a positive odd number, got {patch_size}")
    if levels < 1:
        raise ValueError(f"levels must be at least 1, got {levels}")
    sets = [_check_set(images_a, masks_a, "a"), _check_set(images_b, masks_b, "b")]
    channels = [images[0].shape[2] for images, _ in sets]
    if channels[0] != channels[1]:
        raise ValueError(
            f"both sets need one channel count, got {channels[0]} and {channels[1]}: "
            "pass images with the same number of channels"
        )
    descriptors = [
        pyramid_patches(
            images,
            masks,
            levels=levels,
            patch_size=patch_size,
            patches_per_image=patches_per_image,
            rng=rng,
        )
        for images, masks in sets
    ]

    per_level = np.full(levels, np.nan)
    counts = np.array([[len(da), len(db)] for da, db in zip(*descriptors, strict=True)])
    valid = counts.min(axis=1) >= max(min_patches, 1)
    for level in np.flatnonzero(valid):
        a, b = descriptors[0][level], descriptors[1][level]
        a, b = _normalise_pooled(a, b, patch_size)
        per_level[level] = sliced_wasserstein(a, b, n_projections=n_projections, rng=rng)
    distance = float(per_level[valid].mean()) if valid.any() else float("nan")
    return SwdResult(distance, per_level, valid, counts.astype(np.int64))


def laplacian_pyramid(image: np.ndarray, levels: int) -> list[np.ndarray]:
    """Burt-Adelson Laplacian pyramid, finest band first, Gaussian residual last.

    image : (H, W, C) float
    Returns `levels` float32 arrays; level l is (ceil(H / 2^l), ceil(W / 2^l), C). Summing
    pyrUp of each coarser level back up reconstructs `image` up to float32 rounding.
    """
    image = np.asarray(image, dtype=np.float32)
    if image.ndim != 3:
        raise ValueError(f"image must be (H, W, C), got {image.shape}")
    gaussians = [image]
    for _ in range(levels - 1):
        gaussians.append(_channels_last(cv2.pyrDown(gaussians[-1])))
    bands = [
        fine - _channels_last(cv2.pyrUp(coarse, dstsize=(fine.shape[1], fine.shape[0])))
        for fine, coarse in itertools.pairwise(gaussians)
    ]
    return [*bands, gaussians[-1]]


def pyramid_patches(
    images: Sequence[np.ndarray],
    masks: Sequence[np.ndarray],
    *,
    levels: int,
    patch_size: int,
    patches_per_image: int,
    rng: np.random.Generator,
) -> list[np.ndarray]:
    """Random valid patches of every Laplacian level, pooled over images.

    images : sequence of (H, W, C) float32
    masks  : sequence of (H, W) bool (pixels whose influence is allowed)
    Returns `levels` arrays of shape (n_l, patch_size^2 * C) float32, values in (row, column,
    channel) order; n_l may be 0.
    """
    r = patch_size // 2
    offsets = np.arange(-r, r + 1)
    pooled: list[list[np.ndarray]] = [[] for _ in range(levels)]
    for image, mask in zip(images, masks, strict=True):
        coarsest = -(-min(image.shape[:2]) // 2 ** (levels - 1))
        if coarsest < patch_size:
            raise ValueError(
                f"a {image.shape[0]}x{image.shape[1]} image is {coarsest} px at pyramid level "
                f"{levels - 1}, smaller than a {patch_size} px patch: use fewer levels or larger "
                "images"
            )
        for level, (band, allowed) in enumerate(
            zip(laplacian_pyramid(image, levels), _valid_pyramid(mask, levels), strict=True)
        ):
            centres = _valid_centres(allowed, patch_size)
            if len(centres) == 0:
                continue
            take = rng.choice(
                len(centres), size=min(patches_per_image, len(centres)), replace=False
            )
            rows, cols = centres[take, 0], centres[take, 1]
            patches = band[
                rows[:, None, None] + offsets[None, :, None],
                cols[:, None, None] + offsets[None, None, :],
            ]
            pooled[level].append(patches.reshape(len(take), -1))
    channels = images[0].shape[2]
    return [
        np.concatenate(p) if p else np.zeros((0, patch_size**2 * channels), np.float32)
        for p in pooled
    ]


def sliced_wasserstein(
    a: np.ndarray, b: np.ndarray, *, n_projections: int, rng: np.random.Generator
) -> float:
    """Mean 1-D Wasserstein-1 distance between two point sets over random unit directions.

    a : (n, d) float, b : (m, d) float; n, m >= 1 may differ (quantiles are compared on a common
    grid of max(n, m) levels, exact when n == m).
    """
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1] or not len(a) or not len(b):
        raise ValueError(
            f"point sets must be (n, d) and (m, d) with n, m >= 1, got {a.shape} and {b.shape}"
        )
    directions = rng.standard_normal((a.shape[1], n_projections))
    directions /= np.linalg.norm(directions, axis=0, keepdims=True)
    proj_a, proj_b = np.sort(a @ directions, axis=0), np.sort(b @ directions, axis=0)
    n = max(len(a), len(b))
    quantiles = (np.arange(n) + 0.5) / n
    qa = proj_a[np.floor(quantiles * len(a)).astype(np.int64)]
    qb = proj_b[np.floor(quantiles * len(b)).astype(np.int64)]
    return float(np.mean(np.abs(qa - qb)))


def _check_set(
    images: Sequence[np.ndarray], masks: Sequence[np.ndarray] | None, name: str
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Convert one image set to float32 (H, W, C) images and (H, W) bool masks."""
    images = [np.asarray(im, dtype=np.float32) for im in images]
    if not images:
        raise ValueError(f"images_{name} is empty: pass at least one image")
    for k, im in enumerate(images):
        if im.ndim != 3 or im.shape[2] != images[0].shape[2]:
            raise ValueError(
                f"images_{name}[{k}] must be (H, W, {images[0].shape[2]}), got {im.shape}"
            )
    if masks is None:
        return images, [np.ones(im.shape[:2], dtype=bool) for im in images]
    masks = [np.asarray(m) for m in masks]
    if len(masks) != len(images):
        raise ValueError(
            f"masks_{name} must have one mask per image ({len(images)}), got {len(masks)}"
        )
    for k, (im, m) in enumerate(zip(images, masks, strict=True)):
        if m.shape != im.shape[:2] or m.dtype != bool:
            raise ValueError(
                f"masks_{name}[{k}] must be (H, W) = {im.shape[:2]} bool, got {m.shape} {m.dtype}"
            )
    return images, masks


def _valid_pyramid(mask: np.ndarray, levels: int) -> list[np.ndarray]:
    """Per Laplacian level, the (H_l, W_l) bool pixels computed from allowed pixels only.

    pyrDown blurs with a 5 x 5 kernel and keeps even pixels, so a Gaussian pixel is valid when its
    5 x 5 footprint is; a band pixel also needs the 3 x 3 coarser pixels pyrUp reads. Pixels past
    the image border are allowed (OpenCV reflects the image there).
    """
    gaussian = [mask.astype(np.uint8)]
    for _ in range(levels - 1):
        gaussian.append(cv2.erode(gaussian[-1], np.ones((5, 5), np.uint8))[::2, ::2])
    valid = []
    for fine, coarse in itertools.pairwise(gaussian):
        reach = cv2.erode(coarse, np.ones((3, 3), np.uint8))
        up = np.repeat(np.repeat(reach, 2, axis=0), 2, axis=1)[: fine.shape[0], : fine.shape[1]]
        valid.append((fine & up).astype(bool))
    return [*valid, gaussian[-1].astype(bool)]


def _valid_centres(allowed: np.ndarray, patch_size: int) -> np.ndarray:
    """(k, 2) int64 (row, column) centres whose whole patch lies inside the image and `allowed`."""
    inside = cv2.erode(
        allowed.astype(np.uint8),
        np.ones((patch_size, patch_size), np.uint8),
        borderType=cv2.BORDER_CONSTANT,
        borderValue=0,
    )
    return np.argwhere(inside > 0).astype(np.int64)


def _normalise_pooled(
    a: np.ndarray, b: np.ndarray, patch_size: int
) -> tuple[np.ndarray, np.ndarray]:
    """Normalise (n, p*p*C) descriptors per channel by statistics pooled over both sets."""
    pooled = np.concatenate([a, b]).astype(np.float64)
    per_channel = pooled.reshape(len(pooled), patch_size * patch_size, -1)
    mean = per_channel.mean(axis=(0, 1))
    std = per_channel.std(axis=(0, 1))
    std = np.where(std > 0, std, 1.0)

    def normalise(x: np.ndarray) -> np.ndarray:
        shaped = x.astype(np.float64).reshape(len(x), patch_size * patch_size, -1)
        return ((shaped - mean) / std).reshape(len(x), -1)

    return normalise(a), normalise(b)


def _channels_last(x: np.ndarray) -> np.ndarray:
    """OpenCV drops a trailing channel axis of size 1; put it back."""
    return x[:, :, None] if x.ndim == 2 else x
