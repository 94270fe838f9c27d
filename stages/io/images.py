"""Image files through OpenImageIO: PNG / JPEG / EXR / TIFF in, PNG / EXR / mipmapped `.tx` out.

In memory an image is float32 (H, W, C), row 0 at the top, colours linear. On disk:
- 8- and 16-bit files (PNG, JPEG, ...) hold colour in sRGB; `read_image(srgb=True)` decodes it
  to linear and `write_png(srgb=True)` encodes it. Data images (normals, masks, positions,
  material channels) use `srgb=False` and are stored as plain code values.
- Float files (EXR, float TIFF) hold values as they are; no transfer function is applied.
- An alpha channel (the last of 2 or 4 channels) is never sRGB-coded and is kept unassociated
  (not premultiplied), as PNG stores it.

Writers refuse NaNs (a NaN in a texture is always a bug upstream), write to a temporary name in
the target folder and rename, and write no timestamps, so identical pixels give identical bytes
(the engine's early cut-off relies on that). The one exception is `write_tx`: OpenImageIO's TIFF
writer stamps each MIP level with the current time.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from stages.io.atomic import atomic_path

FIXED_DATETIME = (
    "1970:01:01 00:00:00"  # written instead of the current time, for reproducible bytes
)
_CHANNEL_NAMES = {1: ("Y",), 2: ("Y", "A"), 3: ("R", "G", "B"), 4: ("R", "G", "B", "A")}


class ImageError(ValueError):
    """An image file that cannot be read, or pixels that cannot be written."""


def _oiio():
    import OpenImageIO as oiio  # a hard dependency, imported here to keep module import light

    return oiio


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 sRGB decoding. c : any shape, float, [0, 1] -> same shape float64."""
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 sRGB encoding. x : any shape, float, [0, 1] -> same shape float64."""
    x = np.asarray(x, dtype=np.float64)
    return np.where(
        x <= 0.0031308, 12.92 * x, 1.055 * np.power(np.maximum(x, 0.0), 1 / 2.4) - 0.055
    )


def _colour_channels(n_channels: int) -> slice:
    """Channels that carry colour (the alpha of a 2- or 4-channel image is excluded)."""
    return slice(0, n_channels - 1) if n_channels in (2, 4) else slice(0, n_channels)


def read_image(path: str | os.PathLike, *, srgb: bool = True) -> np.ndarray:
    """Read an image file into float32 (H, W, C), row 0 at the top.

    8/16-bit files are scaled to [0, 1] and, with `srgb=True`, decoded from sRGB to linear (alpha
    stays linear); float files (EXR) come back as stored. Only the first subimage / MIP level is
    read.
    """
    oiio = _oiio()
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"image file {path} does not exist: check the path (a texture named by a mesh file is "
            "looked up relative to that file)"
        )
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)
    inp = oiio.ImageInput.open(str(path), config)
    if inp is None:
        raise ImageError(
            f"cannot read image {path}: {oiio.geterror()}; convert it to PNG, JPEG or EXR"
        )
    try:
        spec = inp.spec()
        integer = spec.format in (oiio.TypeUInt8, oiio.TypeUInt16)
        stored = inp.read_image(0, 0, 0, spec.nchannels, spec.format if integer else "float")
        if stored is None:
            raise ImageError(f"cannot decode image {path}: {inp.geterror()}; is it truncated?")
    finally:
        inp.close()
    stored = stored.reshape(spec.height, spec.width, spec.nchannels)
    if not integer:
        return np.ascontiguousarray(stored, dtype=np.float32)
    img = stored.astype(np.float64) / np.iinfo(stored.dtype).max
    if srgb:
        colour = _colour_channels(spec.nchannels)
        img[..., colour] = srgb_to_linear(img[..., colour])
    return img.astype(np.float32)


def _check_pixels(img: np.ndarray, path: Path, *, allow_inf: bool) -> np.ndarray:
    """(H, W) or (H, W, C) float -> (H, W, C) float32, refusing NaN (and inf unless allowed)."""
    img = np.asarray(img, dtype=np.float32)
    if img.ndim == 2:
        img = img[:, :, None]
    if img.ndim != 3 or img.shape[0] == 0 or img.shape[1] == 0 or img.shape[2] == 0:
        raise ImageError(f"image for {path.name} must be (H, W) or (H, W, C), got {img.shape}")
    bad = np.isnan(img) if allow_inf else ~np.isfinite(img)
    if bad.any():
        kind = "NaN" if allow_inf else "NaN or infinite"
        raise ImageError(
            f"image for {path.name} has {int(bad.sum())} {kind} values: fix the computation that "
            "made it (np.nan_to_num only hides the bug)"
        )
    return img


def _write(path: Path, pixels: np.ndarray, spec) -> None:
    """Write `pixels` (H, W, C) with `spec` to `path` atomically."""
    oiio = _oiio()
    spec.attribute("DateTime", FIXED_DATETIME)
    with atomic_path(path) as tmp:
        out = oiio.ImageOutput.create(str(tmp))
        if out is None:
            raise ImageError(f"no image writer for {path.suffix!r}: {oiio.geterror()}")
        if not out.open(str(tmp), spec) or not out.write_image(pixels):
            message = out.geterror()
            out.close()
            raise ImageError(f"writing {path} failed: {message}")
        out.close()


def write_png(
    path: str | os.PathLike, img: np.ndarray, *, bits: int = 8, srgb: bool = True
) -> None:
    """Write float (H, W) or (H, W, C<=4) in [0, 1] as an 8- or 16-bit PNG.

    With `srgb=True` colour channels are linear in memory and sRGB-encoded on disk (use
    `srgb=False` for data images). Values are clipped to [0, 1] and rounded to the nearest code.
    """
    oiio = _oiio()
    path = Path(path)
    if bits not in (8, 16):
        raise ImageError(f"bits must be 8 or 16, got {bits}: PNG stores 8- or 16-bit samples")
    img = _check_pixels(img, path, allow_inf=False)
    n_channels = img.shape[2]
    if n_channels > 4:
        raise ImageError(f"PNG holds 1 to 4 channels, got {n_channels} for {path.name}: use EXR")
    values = np.clip(img.astype(np.float64), 0.0, 1.0)
    if srgb:
        colour = _colour_channels(n_channels)
        values[..., colour] = linear_to_srgb(values[..., colour])
    dtype = np.uint8 if bits == 8 else np.uint16
    codes = np.round(values * np.iinfo(dtype).max).astype(dtype)
    h, w = codes.shape[:2]
    spec = oiio.ImageSpec(w, h, n_channels, "uint8" if bits == 8 else "uint16")
    spec.channelnames = _CHANNEL_NAMES[n_channels]
    spec.alpha_channel = n_channels - 1 if n_channels in (2, 4) else -1
    spec.attribute("oiio:UnassociatedAlpha", 1)
    if srgb:
        spec.attribute("oiio:ColorSpace", "sRGB")
    _write(path, codes, spec)


def write_exr(path: str | os.PathLike, img: np.ndarray, *, half: bool = False) -> None:
    """Write float (H, W) or (H, W, C) as OpenEXR (zip-compressed), values as given.

    Infinite values are kept (depth buffers use inf for background); NaN is refused.
    `half=True` stores 16-bit floats (max 65504, about 3 significant digits).
    """
    oiio = _oiio()
    path = Path(path)
    img = _check_pixels(img, path, allow_inf=True)
    h, w, n_channels = img.shape
    spec = oiio.ImageSpec(w, h, n_channels, "half" if half else "float")
    spec.channelnames = _CHANNEL_NAMES.get(n_channels, tuple(f"c{i}" for i in range(n_channels)))
    spec.attribute("compression", "zip")
    _write(path, img, spec)


def write_tx(path: str | os.PathLike, img: np.ndarray, *, half: bool = False) -> None:
    """Write float (H, W) or (H, W, C) as a tiled, mipmapped texture (TIFF `.tx`, the format
    renderers' texture systems read fastest) with OpenImageIO's make_texture.

    Values are stored as given (linear), wrap mode periodic (REPEAT, like the project's UV
    sampling). Not byte-reproducible: OpenImageIO stamps each MIP level with the current time.
    """
    oiio = _oiio()
    path = Path(path)
    img = _check_pixels(img, path, allow_inf=False)
    config = oiio.ImageSpec()
    config.attribute("DateTime", FIXED_DATETIME)
    config.attribute("wrapmodes", "periodic,periodic")
    config.set_format("half" if half else "float")
    with atomic_path(path) as tmp:
        if not oiio.ImageBufAlgo.make_texture(
            oiio.MakeTxTexture, oiio.ImageBuf(img), str(tmp), config
        ):
            raise ImageError(f"making texture {path} failed: {oiio.geterror()}")
