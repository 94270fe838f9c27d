"""Folder backend: naming, validation errors that name the files, sRGB decoding."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest

from stages.io.images import srgb_to_linear
from stages.views.folder import ViewFolderError, find_view_files, load_folder_views, read_view

CAMERAS = ["000", "001", "002"]


def _write(path: Path, pixels: np.ndarray, fmt: str = "uint8") -> None:
    """Write (H, W, C) code values (uint8) or floats (EXR) with OpenImageIO."""
    h, w, c = pixels.shape
    out = oiio.ImageOutput.create(str(path))
    out.open(str(path), oiio.ImageSpec(w, h, c, fmt))
    out.write_image(pixels)
    out.close()


def _folder(tmp_path: Path, size=(8, 6)) -> Path:
    h, w = size
    _write(tmp_path / "000.png", np.full((h, w, 3), 188, np.uint8))
    _write(tmp_path / "001.JPG", np.full((h, w, 3), 64, np.uint8))
    _write(tmp_path / "002.exr", np.full((h, w, 3), 0.25, np.float32), "float")
    return tmp_path


def test_reads_one_view_per_camera_in_order_as_linear(tmp_path):
    views = load_folder_views(_folder(tmp_path), CAMERAS, 8, 6)
    assert views.shape == (3, 8, 6, 3) and views.dtype == np.float32
    np.testing.assert_allclose(views[0], srgb_to_linear(188 / 255), atol=1e-6)
    np.testing.assert_allclose(views[1], srgb_to_linear(64 / 255), atol=0.01)  # JPEG is lossy
    np.testing.assert_allclose(views[2], 0.25)  # EXR stays linear


def test_grey_and_alpha_images_become_rgb(tmp_path):
    _write(tmp_path / "g.png", np.full((4, 4, 1), 255, np.uint8))
    _write(
        tmp_path / "a.png",
        np.dstack([np.full((4, 4, 3), 255, np.uint8), np.zeros((4, 4, 1), np.uint8)]),
    )
    np.testing.assert_allclose(read_view(tmp_path / "g.png"), 1.0)
    np.testing.assert_allclose(read_view(tmp_path / "a.png"), 1.0)


def test_missing_cameras_are_named(tmp_path):
    folder = _folder(tmp_path)
    (folder / "001.JPG").unlink()
    with pytest.raises(ViewFolderError, match=r"no image for 2 of 4 cameras: 001, 003 \(expected"):
        find_view_files(folder, [*CAMERAS, "003"])


def test_unexpected_and_doubled_files_are_named_hidden_files_ignored(tmp_path):
    folder = _folder(tmp_path)
    _write(folder / "000.jpg", np.zeros((8, 6, 3), np.uint8))
    _write(folder / "view_7.png", np.zeros((8, 6, 3), np.uint8))
    (folder / "notes.txt").write_text("workflow")
    (folder / ".DS_Store").write_text("")
    with pytest.raises(ViewFolderError) as info:
        find_view_files(folder, CAMERAS)
    message = str(info.value)
    assert "camera 000 has 2 images: 000.jpg, 000.png" in message
    assert "2 unexpected files" in message and "notes.txt, view_7.png" in message
    assert ".DS_Store" not in message


def test_wrong_size_and_unreadable_files_are_all_reported(tmp_path):
    folder = _folder(tmp_path)
    _write(folder / "000.png", np.zeros((16, 6, 3), np.uint8))
    (folder / "002.exr").write_bytes(b"not an exr")
    with pytest.raises(ViewFolderError) as info:
        load_folder_views(folder, CAMERAS, 8, 6)
    message = str(info.value)
    assert "000.png is 6x16, expected 6x8 (width x height) for camera 000" in message
    assert "cannot read view 002.exr" in message


def test_folder_must_exist_and_ids_be_distinct(tmp_path):
    with pytest.raises(ViewFolderError, match="does not exist or is not a directory"):
        find_view_files(tmp_path / "nope", CAMERAS)
    with pytest.raises(ValueError, match="camera_ids must be distinct, got 1 repeats"):
        find_view_files(tmp_path, ["000", "000"])
