"""Fine detail for a completion, taken from a geometry-matched copy of the known texture.

Averaging completions (and the network's posterior-mean first stage) gives the best distortion
figures and a texture without its finest detail: the unseen texels' high-frequency energy is a
tenth of the known texels' on the benchmark, and the texture looks blurred beside the view it
came from. A copy of known patches of matching geometry (`stages.baselines.geometry_nn`) has
the detail, though not in the right places. Its high-pass is added to the unseen texels, scaled
so that their high-pass energy matches the known region's (the one statistic of the detail a
partial texture gives without any truth):

1. `high_pass`: a texture minus its Gaussian blur of `sigma` texels, the blur normalised over
   a mask (so unmapped padding, or unknown texels, do not bleed in).
2. `detail_gain`: g in [0, 1] with mean |c + g d|^2 over the unseen texels equal to the known
   texels' mean |k|^2 (c, d, k the completion's, the donor's and the known texture's high-pass;
   the known texels' measured `2 sigma` texels inside the known region's rim, where the blur
   saw no unknown texel); 0 when the completion is already as detailed, 1 at most (never more
   than the donor's detail).
3. `transfer_detail`: every texel not known becomes `completion + g d`, clipped to [0, 1];
   known texels are bit-identical.
"""

from __future__ import annotations

import cv2
import numpy as np


def high_pass(texture: np.ndarray, mask: np.ndarray, sigma: float) -> np.ndarray:
    """(T, T, 3) texture minus its Gaussian blur (std `sigma` texels) normalised over the (T, T)
    bool `mask`; float32, and zero where no masked texel is within reach of the blur."""
    weight = mask.astype(np.float32)
    tex = np.asarray(texture, dtype=np.float32)
    num = cv2.GaussianBlur(tex * weight[..., None], (0, 0), sigma)
    den = cv2.GaussianBlur(weight, (0, 0), sigma)[..., None]
    reached = den > 1e-6
    return np.where(reached, tex - num / np.where(reached, den, 1.0), 0.0).astype(np.float32)


def detail_gain(completion: np.ndarray, donor: np.ndarray, texture: np.ndarray,
                known: np.ndarray, mapped: np.ndarray, sigma: float) -> float:
    """The gain g of step 2 of the module docstring.

    completion, donor, texture : (T, T, 3) float; texture is the partial texture (its known
                                 texels are what the detail is matched to)
    known, mapped              : (T, T) bool
    """
    source, unseen = known & mapped, mapped & ~known
    inner = cv2.erode(source.astype(np.uint8), np.ones((3, 3), np.uint8),
                      iterations=max(1, round(2 * sigma))) > 0
    if not inner.any() or not unseen.any():
        return 0.0
    k = high_pass(texture, source, sigma)[inner].astype(np.float64)
    c = high_pass(completion, mapped, sigma)[unseen].astype(np.float64)
    d = high_pass(donor, mapped, sigma)[unseen].astype(np.float64)
    target, have = (k * k).sum(axis=1).mean(), (c * c).sum(axis=1).mean()
    dd, cd = (d * d).sum(axis=1).mean(), (c * d).sum(axis=1).mean()
    if have >= target or dd <= 0.0:
        return 0.0
    # dd g^2 + 2 cd g + (have - target) = 0, the positive root (have < target: one exists)
    gain = (-cd + np.sqrt(cd * cd + dd * (target - have))) / dd
    return float(np.clip(gain, 0.0, 1.0))


def transfer_detail(completion: np.ndarray, donor: np.ndarray, texture: np.ndarray,
                    known: np.ndarray, mapped: np.ndarray, *,
                    sigma: float = 2.0) -> tuple[np.ndarray, float]:
    """The completion with the donor's detail in its unseen texels (step 3 of the docstring).

    completion : (T, T, 3) float completed texture; donor : (T, T, 3) float, a completion with
    detail (geometry_nn's); texture : (T, T, 3) the partial texture; known, mapped : (T, T) bool
    returns    : ((T, T, 3) of the completion's dtype, the gain g)
    """
    if completion.shape != donor.shape or completion.shape != texture.shape:
        raise ValueError(f"transfer_detail: completion {completion.shape}, donor {donor.shape} "
                         f"and texture {texture.shape} must have one shape")
    if sigma <= 0:
        raise ValueError(f"detail sigma must be positive (texels), got {sigma}")
    gain = detail_gain(completion, donor, texture, known, mapped, sigma)
    detailed = np.clip(completion + gain * high_pass(donor, mapped, sigma), 0.0, 1.0)
    out = np.where((mapped & ~known)[..., None], detailed, completion)
    return out.astype(completion.dtype), gain
