"""Detail for a completion, band by band, from a donor texture.

Averaging completions (and the network's posterior-mean first stage) gives the best distortion
figures and a texture without its detail, at every scale: on the benchmark's urchin the unseen
texels' energy between Gaussian blurs of 2 and 4 texels is a seventh of the known texels', and
its rendered patches score twice the regression's swd at the middle levels of the pyramid. A
donor texture has the detail: the `surface_kriging` regression (its detail follows the
geometry, so it lies where the truth's tends to) or a `geometry_nn` copy of known patches (the
known texture's own detail, not in the right places). In every band of a difference-of-Gaussians
pyramid (Burt and Adelson's Laplacian pyramid; matching its band energies is how Heeger and
Bergen's texture synthesis matches a texture's statistics), the donor's band is added to the
unseen texels, scaled by the one statistic of the detail a partial texture gives without any
truth, the known texels' band energy:

1. `bands`: a texture's bands, finest first: the texture minus its Gaussian blur of `scales[0]`
   texels, then the differences of successive blurs; each blur normalised over a mask (so
   unmapped padding, or unknown texels, do not bleed in).
2. `band_gain`: g in [0, 1] with mean |c + g d|^2 over the unseen texels equal to
   have + strength (target - have), where have = mean |c|^2 there and target the known texels'
   mean |k|^2 (c, d, k the completion's, the donor's and the known texture's band; the known
   texels measured twice the band's coarser scale inside the known region's rim, where the blur
   saw no unknown texel); 0 when the completion already has that energy, 1 at most (never more
   than the donor's detail).
3. `transfer_detail`: every texel not known becomes `completion + sum_b g_b d_b`, clipped to
   [0, 1]; known texels are bit-identical.

`strength` is a point on the perception-distortion trade-off (Blau and Michaeli 2018): 0 keeps
the averaged completion (the best PSNR), 1 gives every band the known region's energy (the
patch statistics of the known texture, at the most distortion).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import cv2
import numpy as np


def bands(texture: np.ndarray, mask: np.ndarray, scales: Sequence[float]) -> list[np.ndarray]:
    """The (T, T, 3) float32 bands of step 1, finest first (one per scale; the low-pass left
    over is not returned), for a (T, T, 3) texture, a (T, T) bool mask and increasing scales
    in texels."""
    weight = mask.astype(np.float32)
    levels = [np.asarray(texture, dtype=np.float32)]
    weighted = levels[0] * weight[..., None]
    for sigma in scales:
        num = cv2.GaussianBlur(weighted, (0, 0), sigma)
        den = cv2.GaussianBlur(weight, (0, 0), sigma)[..., None]
        levels.append(num / np.maximum(den, 1e-6))
    return [(fine - coarse).astype(np.float32) for fine, coarse in itertools.pairwise(levels)]


def band_gain(completion: np.ndarray, donor: np.ndarray, target: float, strength: float
              ) -> float:
    """The gain g of step 2 for one band: completion and donor are that band's (n, 3) values at
    the unseen texels, target the known texels' mean squared band value."""
    c, d = completion.astype(np.float64), donor.astype(np.float64)
    have = (c * c).sum(axis=1).mean()
    dd, cd = (d * d).sum(axis=1).mean(), (c * d).sum(axis=1).mean()
    wanted = have + strength * (target - have)
    if have >= wanted or dd <= 0.0:
        return 0.0
    # dd g^2 + 2 cd g + (have - wanted) = 0, the positive root (have < wanted: one exists)
    gain = (-cd + np.sqrt(cd * cd + dd * (wanted - have))) / dd
    return float(np.clip(gain, 0.0, 1.0))


def transfer_detail(completion: np.ndarray, donor: np.ndarray, texture: np.ndarray,
                    known: np.ndarray, mapped: np.ndarray, *,
                    scales: Sequence[float] = (1.0, 2.0, 4.0, 8.0),
                    strength: float = 0.5) -> tuple[np.ndarray, list[float]]:
    """The completion with the donor's detail in its unseen texels (step 3 of the docstring).

    completion : (T, T, 3) float completed texture; donor : (T, T, 3) float, a completion with
    detail; texture : (T, T, 3) the partial texture; known, mapped : (T, T) bool
    scales     : increasing Gaussian stds in texels, one band each
    strength   : share in [0, 1] of each band's missing energy to put back
    returns    : ((T, T, 3) of the completion's dtype, the gain of each band)
    """
    if completion.shape != donor.shape or completion.shape != texture.shape:
        raise ValueError(f"transfer_detail: completion {completion.shape}, donor {donor.shape} "
                         f"and texture {texture.shape} must have one shape")
    if not scales or min(scales) <= 0 or list(scales) != sorted(set(scales)):
        raise ValueError(f"detail scales must be increasing positive texels, got {list(scales)}")
    if not 0.0 <= strength <= 1.0:
        raise ValueError(f"detail strength must be in [0, 1], got {strength}")
    source, unseen = known & mapped, mapped & ~known
    if not unseen.any():
        return completion.copy(), [0.0] * len(scales)
    kept = bands(texture, source, scales)
    have, give = bands(completion, mapped, scales), bands(donor, mapped, scales)
    out, gains = completion.astype(np.float32), []
    for sigma, k, c, d in zip(scales, kept, have, give, strict=True):
        inner = cv2.erode(source.astype(np.uint8), np.ones((3, 3), np.uint8),
                          iterations=max(1, round(2 * sigma))) > 0
        gain = 0.0
        if inner.any():
            target = float((k[inner].astype(np.float64) ** 2).sum(axis=1).mean())
            gain = band_gain(c[unseen], d[unseen], target, strength)
        out = out + gain * d
        gains.append(gain)
    detailed = np.where(unseen[..., None], np.clip(out, 0.0, 1.0), completion)
    return detailed.astype(completion.dtype), gains
