"""Artifacts the applications read and write (this module's file I/O; see .notes/formats.md).

Read: a view's partial texture (`backproject.partial_textures`), the view split
(`sample_cameras.split`), a camera (`sample_cameras.cameras`), a face list file.
Written and read: the texture artifact of `complete` and `fill`:

    albedo.png     16-bit sRGB, T x T
    alpha.png      8-bit L (data), 255 = texel has a value
    coverage.json  fractions of texels by source ({"known", "model", "dilation", "hole_fill",
                   "empty"}, "texels"), plus what made it
    material.png   16-bit data, packed (metallic, roughness, 0), when PBR channels exist
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from stages.geometry.cameras import Camera


class PartialView(NamedTuple):
    """One view's back-projected partial texture.

    texture      : (T, T, 3) float32 linear albedo, zero where alpha is 0
    alpha        : (T, T) float32 {0, 1}, texels the view reached
    face_weights : (F,) float32 face sampling weights of the view (sum 1)
    """

    texture: np.ndarray
    alpha: np.ndarray
    face_weights: np.ndarray


class TextureArtifact(NamedTuple):
    """A texture folder in memory.

    albedo   : (T, T, 3) float32 linear
    alpha    : (T, T) float32 {0, 1}
    coverage : the coverage report (JSON-ready)
    material : (T, T, 3) float32 packed material, or None
    """

    albedo: np.ndarray
    alpha: np.ndarray
    coverage: dict[str, Any]
    material: np.ndarray | None = None


def read_partial_view(folder: str | os.PathLike, view_id: str) -> PartialView:
    """<folder>/<view_id>/{texture.png, alpha.png, face_weights.npy} of backproject's output."""
    from stages.io.images import read_image

    root = Path(folder)
    views = json.loads((root / "index.json").read_text())["views"]
    if view_id not in views:
        shown = ", ".join(views[:8]) + (", ..." if len(views) > 8 else "")
        raise ValueError(
            f"view {view_id!r} has no partial texture (kept views: {shown or 'none'}): pick a "
            "view the backproject stage kept"
        )
    base = root / view_id
    alpha = (read_image(base / "alpha.png", srgb=False)[..., 0] > 0.5).astype(np.float32)
    texture = read_image(base / "texture.png")[..., :3] * alpha[..., None]
    weights = np.load(base / "face_weights.npy", allow_pickle=False).astype(np.float32)
    return PartialView(texture, alpha, weights)


def split_test_view(split_path: str | os.PathLike, index: int) -> str:
    """The id of test view number `index` of a split.json."""
    test = json.loads(Path(split_path).read_text())["test"]
    if not 0 <= index < len(test):
        raise ValueError(
            f"view index {index} is out of range: the split has {len(test)} test views "
            f"({', '.join(test[:8])}); pick 0..{len(test) - 1}"
        )
    return str(test[index])


def read_camera(cameras_path: str | os.PathLike, view_id: str) -> Camera:
    """The camera of `view_id` in a cameras.json."""
    entries = json.loads(Path(cameras_path).read_text())["cameras"]
    for entry in entries:
        if entry["id"] == view_id:
            return Camera.from_dict({k: v for k, v in entry.items() if k != "id"})
    raise ValueError(f"cameras.json has no camera {view_id!r} ({len(entries)} cameras)")


def read_faces(path: str | os.PathLike) -> np.ndarray:
    """A face list file: integer face indices separated by whitespace or commas."""
    text = Path(path).read_text().replace(",", " ").split()
    try:
        return np.array([int(word) for word in text], dtype=np.int64)
    except ValueError:
        bad = next(w for w in text if not w.lstrip("-").isdigit())
        raise ValueError(
            f"{path}: face lists hold integer face indices separated by spaces, newlines or "
            f"commas, got {bad!r}"
        ) from None


def write_texture_folder(folder: str | os.PathLike, texture: TextureArtifact) -> None:
    """Write the files of `texture` into `folder` (created if missing)."""
    from stages.io.atomic import atomic_path
    from stages.io.images import write_png

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    write_png(folder / "albedo.png", texture.albedo, bits=16)
    write_png(folder / "alpha.png", texture.alpha, bits=8, srgb=False)
    if texture.material is not None:
        write_png(folder / "material.png", texture.material, bits=16, srgb=False)
    with atomic_path(folder / "coverage.json") as tmp:
        tmp.write_text(json.dumps(texture.coverage, indent=2, sort_keys=True) + "\n")


def read_texture_folder(folder: str | os.PathLike) -> TextureArtifact:
    """Read a folder written by `write_texture_folder`."""
    from stages.io.images import read_image

    folder = Path(folder)
    if not (folder / "albedo.png").is_file():
        raise FileNotFoundError(
            f"{folder} holds no texture (albedo.png missing): pass the texture output of the "
            "complete or fill stage"
        )
    albedo = read_image(folder / "albedo.png")[..., :3]
    alpha = (read_image(folder / "alpha.png", srgb=False)[..., 0] > 0.5).astype(np.float32)
    material_path = folder / "material.png"
    material = read_image(material_path, srgb=False)[..., :3] if material_path.is_file() else None
    coverage_path = folder / "coverage.json"
    coverage = json.loads(coverage_path.read_text()) if coverage_path.is_file() else {}
    return TextureArtifact(albedo, alpha, coverage, material)
