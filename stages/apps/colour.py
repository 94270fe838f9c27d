"""Colour correction of predicted colours against a reference region, as plain array functions.

The completion model sometimes drifts in colour from the reference. Like the official GLOSS code,
the predictions can be pulled back towards the reference with one of two corrections:

- `reinhard_transfer`: Reinhard colour transfer (Reinhard, Ashikhmin, Gooch and Shirley 2001,
  "Color Transfer between Images"). In a decorrelated opponent space, each channel of the source
  set is shifted and scaled so that its mean and standard deviation become the reference's:
      lab' = (lab - mean_s) * std_r / std_s + mean_r      (per channel)
  The paper uses Ruderman's l-alpha-beta; here CIE L*a*b* (D65 white, sRGB primaries), L in
  [0, 100], a and b roughly [-128, 127]. Only statistics move, so it needs no
  paired samples: any region of known colour serves as the reference.
- `fit_polynomial` / `PolynomialColourMap`: least squares polynomial colour correction over
  paired samples (the predicted and the true colour of the same pixels), the map
      f(c) = c + sum_t W_t m_t(c),   m_t all monomials r^i g^j b^k with i + j + k <= degree,
  whose span for degree >= 1 is every polynomial map of that degree (degree 1: affine; 2 and 3:
  Hong, Luo and Rhodes 2001; see Finlayson, Mackiewicz and Hurlbert 2015, "Color correction
  using root-polynomial regression", for the exposure-invariant variant, not implemented here).
  A ridge term on W pulls a poorly determined fit towards the identity, not towards black;
  with too few samples for the degree asked, a lower degree is fitted (degree 0 is a colour
  offset).

`correct_colours` picks one of `COLOUR_CORRECTIONS` by name.

Colours everywhere are linear RGB floats, (..., 3), nominally [0, 1]; results are float32,
clipped to [0, 1], with the input's leading shape. Lab conversions use OpenCV's linear-RGB codes
(`COLOR_LRGB2Lab`, `COLOR_Lab2LRGB`): they give the same L*a*b* as encoding with
`stages.io.images.linear_to_srgb` and converting with `COLOR_RGB2Lab`, but that sRGB path goes
through a coarse lookup table for float input (errors up to ~0.6 in a* and b*, ~3e-3 in sRGB on
a round trip; opencv/opencv#12808), too coarse to match statistics or to be an identity.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations_with_replacement

import cv2
import numpy as np

COLOUR_CORRECTIONS = ("none", "reinhard", "polynomial")  # names `correct_colours` accepts


# -- Lab -------------------------------------------------------------------------------------


def linear_rgb_to_lab(colours: np.ndarray) -> np.ndarray:
    """CIE L*a*b* (D65) of linear RGB. colours : (..., 3) float, clipped to [0, 1] ->
    (..., 3) float32, L in [0, 100], a and b roughly [-128, 127]."""
    rgb = np.clip(_as_colours(colours, "colours"), 0.0, 1.0).astype(np.float32)
    return _cvt(rgb, cv2.COLOR_LRGB2Lab)


def lab_to_linear_rgb(lab: np.ndarray) -> np.ndarray:
    """Linear RGB of CIE L*a*b* (D65). lab : (..., 3) float -> (..., 3) float32 in [0, 1];
    colours outside the RGB gamut are clipped per channel."""
    lab = _as_colours(lab, "lab").astype(np.float32)
    return np.clip(_cvt(lab, cv2.COLOR_Lab2LRGB), 0.0, 1.0)


# -- Reinhard transfer ------------------------------------------------------------------------


def reinhard_transfer(
    colours: np.ndarray,
    source_mask: np.ndarray | None,
    reference: np.ndarray,
    reference_mask: np.ndarray | None,
    *,
    min_std: float = 0.1,
) -> np.ndarray:
    """Match the Lab mean and std of `colours[source_mask]` to `reference[reference_mask]`.

    colours        : (..., 3) float, linear RGB [0, 1] (clipped): an (H, W, 3) image, (N, 3)
                     texels, ...
    source_mask    : colours.shape[:-1] bool, the colours whose statistics are measured (the
                     model's predictions, say); None for all of them
    reference      : (..., 3) float, linear RGB [0, 1]; any leading shape
    reference_mask : reference.shape[:-1] bool, the colours to match (the known region); None for
                     all of them
    min_std        : Lab units; a source channel with a smaller std keeps scale 1 (it is only
                     shifted), so a flat source is not blown up into noise: a constant source
                     becomes the reference's mean colour
    returns        : colours.shape float32, linear RGB in [0, 1]; every colour is transformed,
                     masked or not. Out of gamut results are clipped, so the statistics match
                     exactly only when the result stays in gamut.
    """
    # 1. Inputs.
    colours = _as_colours(colours, "colours")
    reference = _as_colours(reference, "reference")
    source_mask = _as_mask(source_mask, colours, "source_mask", "colours")
    reference_mask = _as_mask(reference_mask, reference, "reference_mask", "reference")
    _check_finite(colours, "colours")
    _check_finite(reference[reference_mask], "reference[reference_mask]")

    # 2. Lab statistics of the two sets (float64 sums over float32 Lab).
    lab = linear_rgb_to_lab(colours).astype(np.float64)
    reference_lab = linear_rgb_to_lab(reference[reference_mask]).astype(np.float64)
    source_mean, source_std = lab[source_mask].mean(axis=0), lab[source_mask].std(axis=0)
    reference_mean, reference_std = reference_lab.mean(axis=0), reference_lab.std(axis=0)

    # 3. Per channel shift and scale, applied to every colour.
    flat = source_std < min_std
    scale = np.where(flat, 1.0, reference_std / np.where(flat, 1.0, source_std))
    return lab_to_linear_rgb((lab - source_mean) * scale + reference_mean)


# -- Polynomial fit -------------------------------------------------------------------------


@dataclass(frozen=True)
class PolynomialColourMap:
    """f(c) = c + sum_t coefficients[t] * prod_k c_k ** exponents[t, k], fitted by
    `fit_polynomial`; linear RGB in, linear RGB out.

    degree           : the degree fitted (may be below the one asked for, see `fit_polynomial`)
    requested_degree : the degree asked for
    exponents        : (T, 3) int64, the powers of r, g, b in each monomial, by total degree
    coefficients     : (T, 3) float64, the correction's weight of each monomial per output channel
    n_samples        : the pairs it was fitted on
    """

    degree: int
    requested_degree: int
    exponents: np.ndarray
    coefficients: np.ndarray
    n_samples: int

    def apply(self, colours: np.ndarray) -> np.ndarray:
        """colours : (..., 3) float, linear RGB -> colours.shape float32, clipped to [0, 1]."""
        colours = _as_colours(colours, "colours")
        _check_finite(colours, "colours")
        c = colours.astype(np.float64)
        out = c.copy()
        for powers, weights in zip(self.exponents, self.coefficients, strict=True):
            out += _monomial(c, powers)[..., None] * weights  # one term at a time: memory (..., 3)
        return np.clip(out, 0.0, 1.0).astype(np.float32)


def fit_polynomial(
    pred: np.ndarray,
    target: np.ndarray,
    degree: int = 2,
    *,
    ridge: float = 1e-5,
    samples_per_term: int = 10,
) -> PolynomialColourMap:
    """Least squares polynomial map from predicted to target colours over paired samples.

    pred, target     : (N, 3) float, linear RGB; row i of both is the same pixel (predicted and
                       true colour), N >= 1
    degree           : 1 (affine), 2 or 3 (0, an offset, is allowed too): all monomials of
                       r, g, b up to that total degree, 4, 10 or 20 terms
    ridge            : > 0, weight of the penalty on the correction per sample,
                       min_W mean_i |f(pred_i) - target_i|^2 + ridge |W|^2, so a fit the samples do
                       not pin down stays near the identity
    samples_per_term : the degree used is the highest <= `degree` with at least this many samples
                       per term (degree 0 needs one sample); recorded in the result's `degree`
    returns          : the fitted `PolynomialColourMap`
    """
    # 1. Inputs.
    pred = np.asarray(pred, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    if pred.ndim != 2 or pred.shape[1] != 3 or pred.shape != target.shape:
        raise ValueError(
            f"pred and target must be paired (N, 3) colours of the same N, got {pred.shape} and "
            f"{target.shape}: flatten the pixels (colours.reshape(-1, 3)) and pair them row by row"
        )
    if len(pred) == 0:
        raise ValueError("pred and target hold no samples: pass at least one colour pair")
    _check_finite(pred, "pred")
    _check_finite(target, "target")
    if degree not in (0, 1, 2, 3) or not ridge > 0 or samples_per_term < 1:
        raise ValueError(
            f"need degree in 0..3, ridge > 0 and samples_per_term >= 1, got {degree}, {ridge}, "
            f"{samples_per_term}"
        )

    # 2. The degree the samples support.
    used = degree
    while used > 0 and len(pred) < samples_per_term * len(_exponents(used)):
        used -= 1
    exponents = _exponents(used)

    # 3. Ridge regression of the residual target - pred on the monomials of pred.
    design = np.stack([_monomial(pred, powers) for powers in exponents], axis=1)  # (N, T)
    n = len(pred)
    gram = design.T @ design / n + ridge * np.eye(len(exponents))
    coefficients = np.linalg.solve(gram, design.T @ (target - pred) / n)
    return PolynomialColourMap(
        degree=used,
        requested_degree=degree,
        exponents=exponents,
        coefficients=coefficients,
        n_samples=n,
    )


# -- One entry point ------------------------------------------------------------------------


def correct_colours(
    method: str,
    colours: np.ndarray,
    *,
    pred_pairs: np.ndarray | None = None,
    target_pairs: np.ndarray | None = None,
    source_mask: np.ndarray | None = None,
    reference: np.ndarray | None = None,
    reference_mask: np.ndarray | None = None,
    degree: int = 2,
) -> np.ndarray:
    """Correct `colours` by the method named, one of `COLOUR_CORRECTIONS`.

    method   : "none" (clip only), "reinhard" (needs `reference`; `source_mask` and
               `reference_mask` default to everything; see `reinhard_transfer`) or "polynomial"
               (needs `pred_pairs` and `target_pairs`, (N, 3) each, and uses `degree`; see
               `fit_polynomial`)
    colours  : (..., 3) float, linear RGB
    returns  : colours.shape float32, linear RGB in [0, 1]
    """
    check_correction(method)
    if method == "none":
        colours = _as_colours(colours, "colours")
        _check_finite(colours, "colours")
        return np.clip(colours, 0.0, 1.0).astype(np.float32)
    if method == "reinhard":
        if reference is None:
            raise ValueError(
                "colour correction 'reinhard' needs reference=, the (..., 3) linear RGB colours "
                "to match (and reference_mask= to select the known ones)"
            )
        return reinhard_transfer(colours, source_mask, reference, reference_mask)
    if pred_pairs is None or target_pairs is None:  # polynomial
        raise ValueError(
            "colour correction 'polynomial' needs pred_pairs= and target_pairs=, (N, 3) "
            "predicted and true colours of the same pixels"
        )
    return fit_polynomial(pred_pairs, target_pairs, degree).apply(colours)


def check_correction(method: str) -> None:
    """Raise ValueError unless `method` is one of `COLOUR_CORRECTIONS`."""
    if method not in COLOUR_CORRECTIONS:
        raise ValueError(f"unknown colour correction {method!r}: use one of {COLOUR_CORRECTIONS}")


# -- Helpers -------------------------------------------------------------------------------


def _as_colours(colours: np.ndarray, name: str) -> np.ndarray:
    """(..., 3) floating array, or a ValueError naming `name`."""
    colours = np.asarray(colours)
    if colours.ndim < 1 or colours.shape[-1] != 3 or not np.issubdtype(colours.dtype, np.floating):
        raise ValueError(
            f"{name} must be (..., 3) float RGB, got shape {colours.shape} dtype {colours.dtype}: "
            "drop any alpha channel (colours[..., :3]); decode 8-bit sRGB with "
            "stages.io.images.srgb_to_linear(pixels / 255)"
        )
    return colours


def _as_mask(mask: np.ndarray | None, colours: np.ndarray, name: str, of: str) -> np.ndarray:
    """A bool mask of `colours`' leading shape selecting at least one colour (None: all)."""
    if mask is None:
        mask = np.ones(colours.shape[:-1], dtype=bool)
    mask = np.asarray(mask)
    if mask.dtype != np.bool_ or mask.shape != colours.shape[:-1]:
        raise ValueError(
            f"{name} must be a bool array of {of}.shape[:-1] = {colours.shape[:-1]}, got "
            f"{mask.dtype} {mask.shape}: pass one True per colour to use, or None for all"
        )
    if not mask.any():
        raise ValueError(
            f"{name} selects no colours of {of}: pass a mask with at least one True, or None for "
            "all (with nothing to measure there is nothing to correct)"
        )
    return mask


def _check_finite(values: np.ndarray, name: str) -> None:
    bad = ~np.isfinite(values)
    if bad.any():
        raise ValueError(
            f"{name} holds {int(bad.sum())} NaN or infinite values: fix them upstream, or leave "
            "those colours out (masks select which are used)"
        )


def _cvt(values: np.ndarray, code: int) -> np.ndarray:
    """cv2.cvtColor over (..., 3) float32 (OpenCV wants an image: (N, 1, 3), contiguous)."""
    if values.size == 0:
        return np.zeros(values.shape, dtype=np.float32)
    image = np.ascontiguousarray(values.reshape(-1, 1, 3), dtype=np.float32)
    return cv2.cvtColor(image, code).reshape(values.shape)


def _exponents(degree: int) -> np.ndarray:
    """(T, 3) int64 powers of r, g, b of every monomial of total degree <= `degree`."""
    rows = [np.zeros(3, dtype=np.int64)]
    for d in range(1, degree + 1):
        for channels in combinations_with_replacement(range(3), d):
            rows.append(np.bincount(channels, minlength=3).astype(np.int64))
    return np.stack(rows)


def _monomial(c: np.ndarray, powers: np.ndarray) -> np.ndarray:
    """prod_k c[..., k] ** powers[k] : (..., 3) float64 -> (...) float64."""
    out = np.ones(c.shape[:-1], dtype=np.float64)
    for k, p in enumerate(powers):
        if p:
            out = out * c[..., k] ** p
    return out
