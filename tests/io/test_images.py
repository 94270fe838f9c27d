"""Image files: PNG 8/16-bit sRGB round trips within one code value, EXR exact, .tx mipmaps,
data images without sRGB, clear errors, atomic and reproducible writes."""

from __future__ import annotations

import numpy as np
import OpenImageIO as oiio
import pytest

from stages.io.images import (
    ImageError,
    linear_to_srgb,
    read_image,
    srgb_to_linear,
    write_exr,
    write_png,
    write_tx,
)


@pytest.fixture
def image() -> np.ndarray:
    return np.random.default_rng(7).random((17, 23, 3)).astype(np.float32)


def test_srgb_transfer_is_inverse_and_matches_the_standard():
    x = np.linspace(0, 1, 1001)
    np.testing.assert_allclose(srgb_to_linear(linear_to_srgb(x)), x, atol=1e-12)
    assert linear_to_srgb(0.0031308) == pytest.approx(0.0031308 * 12.92)
    assert srgb_to_linear(0.5) == pytest.approx(0.214041140, abs=1e-9)


@pytest.mark.parametrize("bits", [8, 16])
def test_png_round_trip_within_one_code_value(tmp_path, image, bits):
    path = tmp_path / "albedo.png"
    write_png(path, image, bits=bits)
    back = read_image(path)
    assert back.shape == image.shape and back.dtype == np.float32
    scale = 2**bits - 1
    code_error = np.abs(linear_to_srgb(back) - linear_to_srgb(image)) * scale
    assert code_error.max() <= 0.5 + 1e-3  # rounding to the nearest code, in sRGB code values
    stored = oiio.ImageInput.open(str(path))
    assert stored.spec().format == (oiio.TypeUInt8 if bits == 8 else oiio.TypeUInt16)
    stored.close()


def test_png_with_alpha_keeps_alpha_linear_and_unpremultiplied(tmp_path):
    rgba = np.zeros((4, 4, 4), np.float32)
    rgba[..., :3] = 0.5
    rgba[..., 3] = 0.25
    write_png(tmp_path / "a.png", rgba)
    back = read_image(tmp_path / "a.png")
    np.testing.assert_allclose(back[..., 3], 0.25, atol=0.5 / 255)
    np.testing.assert_allclose(back[..., :3], 0.5, atol=0.01)  # colour not multiplied by alpha


def test_data_png_is_stored_as_plain_code_values(tmp_path):
    normals = np.full((3, 3, 3), 0.5, np.float32)
    write_png(tmp_path / "n.png", normals, srgb=False)
    stored = oiio.ImageInput.open(str(tmp_path / "n.png"))
    codes = stored.read_image(0, 0, 0, 3, oiio.TypeUInt8)
    stored.close()
    assert np.all(codes == 128)
    np.testing.assert_allclose(read_image(tmp_path / "n.png", srgb=False), 128 / 255)


def test_exr_round_trip_is_exact_and_keeps_inf(tmp_path, image):
    depth = image[..., 0].copy()
    depth[0, 0] = np.inf
    write_exr(tmp_path / "rgb.exr", image)
    write_exr(tmp_path / "depth.exr", depth)
    assert np.array_equal(read_image(tmp_path / "rgb.exr"), image)
    back = read_image(tmp_path / "depth.exr")
    assert back.shape == (17, 23, 1) and np.array_equal(back[..., 0], depth)


def test_half_exr_is_within_half_precision(tmp_path, image):
    write_exr(tmp_path / "h.exr", image, half=True)
    np.testing.assert_allclose(read_image(tmp_path / "h.exr"), image, rtol=1e-3, atol=1e-4)


def test_tx_is_tiled_and_mipmapped(tmp_path, image):
    write_tx(tmp_path / "t.tx", image)
    inp = oiio.ImageInput.open(str(tmp_path / "t.tx"))
    spec = inp.spec()
    levels = 0
    while inp.seek_subimage(0, levels):
        levels += 1
    inp.close()
    assert spec.tile_width > 0 and levels == 5  # 23 -> 11 -> 5 -> 2 -> 1 px wide
    assert np.array_equal(read_image(tmp_path / "t.tx"), image)


def test_writes_are_reproducible_and_leave_no_temporary_files(tmp_path, image):
    for name in ("a.png", "b.png", "a.exr", "b.exr"):
        (write_png if name.endswith("png") else write_exr)(tmp_path / name, image)
    assert (tmp_path / "a.png").read_bytes() == (tmp_path / "b.png").read_bytes()
    assert (tmp_path / "a.exr").read_bytes() == (tmp_path / "b.exr").read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.exr", "a.png", "b.exr", "b.png"]


def test_nan_is_refused_and_nothing_is_written(tmp_path, image):
    image[2, 3, 1] = np.nan
    with pytest.raises(ImageError, match=r"1 NaN or infinite values: fix the computation"):
        write_png(tmp_path / "x.png", image)
    with pytest.raises(ImageError, match=r"has 1 NaN values"):
        write_exr(tmp_path / "x.exr", image)
    assert list(tmp_path.iterdir()) == []


def test_missing_and_unreadable_files_have_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"image file .*nope.png does not exist: check"):
        read_image(tmp_path / "nope.png")
    (tmp_path / "broken.png").write_bytes(b"\x89PNG not really")
    with pytest.raises(ImageError, match=r"cannot read image .*broken.png: .*convert it to PNG"):
        read_image(tmp_path / "broken.png")


def test_bad_arguments_are_explained(tmp_path, image):
    with pytest.raises(ImageError, match="bits must be 8 or 16, got 12"):
        write_png(tmp_path / "x.png", image, bits=12)
    with pytest.raises(ImageError, match="PNG holds 1 to 4 channels, got 5"):
        write_png(tmp_path / "x.png", np.zeros((2, 2, 5)))
    with pytest.raises(FileNotFoundError, match="create it before writing"):
        write_png(tmp_path / "missing" / "x.png", image)


def test_jpeg_and_palette_png_decode_from_srgb(tmp_path):
    from PIL import Image

    codes = np.full((8, 8, 3), 188, np.uint8)  # sRGB 188 is linear 0.5029
    Image.fromarray(codes).save(tmp_path / "c.jpg", quality=100)
    Image.fromarray(codes).quantize(colors=2).save(tmp_path / "p.png")  # palette PNG
    np.testing.assert_allclose(read_image(tmp_path / "c.jpg"), srgb_to_linear(188 / 255), atol=4e-3)
    np.testing.assert_allclose(read_image(tmp_path / "p.png"), srgb_to_linear(188 / 255), atol=1e-6)
