"""Folder backend of generate_views: views made elsewhere (e.g. in ComfyUI from the exported
control images), one image per camera, validated and read as linear RGB.

Naming: `<camera_id>.png`, `<camera_id>.jpg` / `.jpeg` (sRGB, 8 or 16 bit) or `<camera_id>.exr`
(linear float), extension case-insensitive, directly in the folder. Every camera needs exactly
one image at the expected resolution; any other file, except hidden ones (dot files), is an
error, so a stale or misnamed view cannot slip in. Grey images are repeated to RGB, alpha is
dropped. All problems are collected and reported together, naming the files.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from stages.io.images import ImageError, read_image

VIEW_EXTENSIONS = (".png", ".jpg", ".jpeg", ".exr")


class ViewFolderError(ValueError):
    """A views folder does not match the cameras; the message lists every problem."""


def find_view_files(folder: Path, camera_ids: Sequence[str]) -> dict[str, Path]:
    """Map each camera id to its image in `folder`, checking names only.

    folder     : directory with one image per camera
    camera_ids : distinct ids, as the cameras artifact names them (e.g. "007")
    returns {camera_id: path} in `camera_ids` order
    raises ViewFolderError naming missing cameras, cameras with several images and unexpected
           files
    """
    folder = Path(folder)
    ids = [str(c) for c in camera_ids]
    if len(set(ids)) != len(ids):
        raise ValueError(f"camera_ids must be distinct, got {len(ids) - len(set(ids))} repeats")
    if not folder.is_dir():
        raise ViewFolderError(f"views folder {folder} does not exist or is not a directory")

    found: dict[str, list[Path]] = {c: [] for c in ids}
    unexpected: list[str] = []
    for path in sorted(folder.iterdir()):
        if path.name.startswith("."):
            continue
        if path.is_file() and path.suffix.lower() in VIEW_EXTENSIONS and path.stem in found:
            found[path.stem].append(path)
        else:
            unexpected.append(path.name)

    problems = []
    missing = [c for c in ids if not found[c]]
    if missing:
        problems.append(
            f"no image for {len(missing)} of {len(ids)} cameras: {_names(missing)} "
            f"(expected <camera_id>{'|'.join(VIEW_EXTENSIONS)})"
        )
    several = {c: paths for c, paths in found.items() if len(paths) > 1}
    for c, paths in several.items():
        problems.append(f"camera {c} has {len(paths)} images: {_names([p.name for p in paths])}")
    if unexpected:
        problems.append(
            f"{len(unexpected)} unexpected files (not <camera_id>{'|'.join(VIEW_EXTENSIONS)} "
            f"for the {len(ids)} cameras): {_names(unexpected)}"
        )
    if problems:
        raise ViewFolderError(f"views folder {folder}: " + "; ".join(problems))
    return {c: found[c][0] for c in ids}


def read_view(path: Path) -> np.ndarray:
    """Read one view image as linear RGB (stages.io.images.read_image: 8/16-bit files are
    sRGB-decoded, float files such as EXR are kept as stored).

    path    : .png / .jpg / .jpeg or .exr
    returns (H, W, 3) float32 linear RGB
    raises ViewFolderError when the file cannot be read
    """
    try:
        pixels = read_image(path, srgb=True)
    except (OSError, ImageError) as exc:
        raise ViewFolderError(f"cannot read view {Path(path).name}: {exc}") from exc
    channels = pixels.shape[2]
    rgb = np.repeat(pixels[..., :1], 3, axis=2) if channels < 3 else pixels[..., :3]
    return np.ascontiguousarray(rgb, dtype=np.float32)


def load_folder_views(
    folder: Path, camera_ids: Sequence[str], height: int, width: int
) -> np.ndarray:
    """Validate `folder` against the cameras and read every view.

    folder        : directory with one image per camera (see the module docstring for naming)
    camera_ids    : distinct camera ids, in the order of the returned views
    height, width : the resolution every view must have (the control images' resolution)
    returns (n, height, width, 3) float32 linear RGB, in `camera_ids` order
    raises ViewFolderError listing every missing, doubled, unexpected, unreadable or wrongly
           sized file
    """
    files = find_view_files(folder, camera_ids)
    views = np.zeros((len(files), height, width, 3), dtype=np.float32)
    problems = []
    for i, (camera_id, path) in enumerate(files.items()):
        try:
            image = read_view(path)
        except ViewFolderError as exc:
            problems.append(str(exc))
            continue
        if image.shape[:2] != (height, width):
            problems.append(
                f"{path.name} is {image.shape[1]}x{image.shape[0]}, expected {width}x{height} "
                f"(width x height) for camera {camera_id}"
            )
            continue
        views[i] = image
    if problems:
        raise ViewFolderError(f"views folder {folder}: " + "; ".join(problems))
    return views


def _names(names: Sequence[str], limit: int = 10) -> str:
    shown = ", ".join(names[:limit])
    return shown + (f" and {len(names) - limit} more" if len(names) > limit else "")
