"""Shared figure helpers: display conversion, contact sheet layout, atomic PNGs, loss plots and the
HTML report folder."""

from __future__ import annotations

import re

import cv2
import numpy as np
import pytest

from stages.figures import (
    HtmlReport,
    contact_sheet,
    infer_kind,
    loss_plot,
    save_png,
    to_display,
)
from stages.io.images import linear_to_srgb


def test_linear_to_srgb_reference_values():
    np.testing.assert_allclose(
        linear_to_srgb([0.0, 0.0031308, 0.18, 1.0]), [0.0, 0.04045, 0.4613561, 1.0], atol=1e-6
    )


def test_display_kinds_are_inferred_and_converted():
    mask = np.zeros((4, 4), bool)
    mask[0, 0] = True
    normals = np.zeros((4, 4, 3), np.float32)
    normals[..., 2] = 1.0
    normals[0, 0] = (-1.0, 0.0, 0.0)
    depth = np.linspace(2.0, 4.0, 16).reshape(4, 4)
    assert [infer_kind(x) for x in (mask, normals, depth, np.full((4, 4, 3), 0.5))] == [
        "mask",
        "normal",
        "scalar",
        "color",
    ]
    assert to_display(mask)[0, 0].tolist() == [255, 255, 255] and to_display(mask)[1, 1].max() == 0
    assert to_display(normals)[0, 0].tolist() == [0, 128, 128]
    assert to_display(normals)[1, 1].tolist() == [128, 128, 255]
    assert to_display(depth)[0, 0, 0] == 0 and to_display(depth)[3, 3, 0] == 255
    assert to_display(np.full((2, 2, 3), 0.18))[0, 0].tolist() == [118, 118, 118]  # sRGB-encoded
    rgba = np.zeros((2, 2, 4))
    assert to_display(rgba)[0, 0].tolist() == [128, 128, 128]  # transparent shows mid grey
    nan = np.full((2, 2, 3), np.nan)
    assert to_display(nan, "color").max() == 0
    with pytest.raises(ValueError, match="kind must be one of"):
        to_display(mask, "depth")


def test_contact_sheet_shape_and_label_strips():
    images = [np.random.default_rng(k).random((32, 48, 3)) for k in range(5)]
    images.append(np.ones((10, 10), bool))
    sheet = contact_sheet(images, labels=[f"view {k}" for k in range(6)], cols=4, tile=64)
    assert sheet.shape == (2 * (64 + 20), 4 * 64, 3) and sheet.dtype == np.uint8
    assert sheet[64:84, :64].max() > 200  # label text drawn in the first strip
    assert contact_sheet(images[:4], tile=50).shape == (100, 100, 3)  # 2 x 2, no strips
    # a wide image is fitted by its width, centred vertically; the mask tile is all white inside
    assert (sheet[84 + 2 : 84 + 62, 64 + 2 : 64 + 62] == 255).all()
    with pytest.raises(ValueError, match="labels must name each of the 6 images, got 2"):
        contact_sheet(images, labels=["a", "b"])


def test_save_png_round_trips_and_leaves_no_temporary_file(tmp_path):
    image = np.random.default_rng(0).integers(0, 256, (9, 7, 3), dtype=np.uint8)
    path = save_png(tmp_path / "sub" / "x.png", image)
    back = cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_UNCHANGED), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(back, image)
    assert [p.name for p in path.parent.iterdir()] == ["x.png"]
    with pytest.raises(ValueError, match="convert float images with to_display"):
        save_png(tmp_path / "y.png", image / 255.0)


def test_loss_plot_writes_a_png(tmp_path):
    steps = np.arange(50)
    path = loss_plot(
        tmp_path / "loss.png",
        {"train": (steps, 1.0 / (steps + 1)), "eval": (steps[::10], 1.5 / (steps[::10] + 1))},
    )
    image = cv2.imread(str(path))
    assert image.shape == (400, 640, 3)
    with pytest.raises(ValueError, match="must be two 1-D arrays of one length"):
        loss_plot(tmp_path / "bad.png", {"train": (steps, steps[:3])})


def test_html_report_writes_a_folder_naming_every_image_and_table(tmp_path):
    existing = save_png(tmp_path / "turntable.png", np.zeros((8, 8, 3), np.uint8))
    report = HtmlReport("fish <evaluation>")
    report.heading("Completions")
    report.text("Opposite side of the test view.\n\nSecond paragraph & more.")
    report.image(np.random.default_rng(0).random((16, 16, 3)), caption="gloss opposite")
    report.image(np.ones((16, 16), bool), caption="telea mask")
    report.image(existing, caption="lit turntable")
    report.table(
        [["gloss", 0.123456, 21.5], ["telea", 0.25, None]],
        columns=["method", "swd", "psnr_unseen"],
        caption="metrics",
        bold={(0, 1), (0, 2)},
    )
    index = report.write(tmp_path / "report")

    page = index.read_text()
    names = re.findall(r'<img src="([^"]+)"', page)
    assert names == [
        "figure_001_gloss_opposite.png",
        "figure_002_telea_mask.png",
        "figure_003_lit_turntable.png",
    ]
    assert sorted(p.name for p in index.parent.iterdir()) == sorted([*names, "index.html"])
    assert cv2.imread(str(index.parent / names[0])).shape == (16, 16, 3)
    for text in (
        "fish &lt;evaluation&gt;",
        "<h2>Completions</h2>",
        "Second paragraph &amp; more.",
        "<th>method</th><th>swd</th><th>psnr_unseen</th>",
        "<td>gloss</td><td><strong>0.1235</strong></td><td><strong>21.5</strong></td>",
        "<td>telea</td><td>0.25</td><td></td>",
        "<figcaption>lit turntable</figcaption>",
        "<caption>metrics</caption>",
    ):
        assert text in page
    with pytest.raises(FileNotFoundError, match="does not exist: pass an existing image file"):
        report.image(tmp_path / "absent.png")
    with pytest.raises(ValueError, match=r"table row 0 has 2 cells, expected 3"):
        report.table([["a", 1]], columns=["x", "y", "z"])


def test_save_mp4_writes_h264_with_every_frame_and_plays_in_the_report(tmp_path):
    from stages.figures import save_mp4
    from tests.media import mp4_stream

    frames = [np.full((33, 47, 3), 20 * k, np.uint8) for k in range(7)]  # odd sides
    path = save_mp4(tmp_path / "spin.mp4", frames)
    assert mp4_stream(path) == ("h264", 7, (48, 34))
    assert [p.name for p in tmp_path.iterdir()] == ["spin.mp4"]  # no temporary left
    report = HtmlReport("r")
    report.image(path, "spin")
    page = report.write(tmp_path / "report").read_text()
    assert '<video src="figure_001_spin.mp4"' in page and "<img" not in page
    with pytest.raises(ValueError, match="one size"):
        save_mp4(tmp_path / "bad.mp4", [frames[0], np.zeros((8, 8, 3), np.uint8)])
    assert not (tmp_path / "bad.mp4").exists()
