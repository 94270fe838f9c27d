"""Figures every stage shares: contact sheets of labelled tiles, PNG files, loss plots and a small
self-contained HTML report.

This is an I/O module: `save_png`, `loss_plot` and `HtmlReport.write` touch the file system, and
every file is written to a temporary name in the same folder and renamed, so a crash never leaves a
half-written figure. `to_display` and `contact_sheet` are pure and return uint8 arrays.

Display conventions (DESIGN.md, "Conventions"): colour images are linear float in [0, 1] and are
sRGB-encoded for display; uint8 images are taken as already sRGB; camera-frame normals in [-1, 1]
map to RGB as (n + 1) / 2 without gamma; masks show white where True.
"""

from __future__ import annotations

import html
import io
import os
import re
import shutil
import tempfile
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from stages.io.images import linear_to_srgb

DISPLAY_KINDS = ("color", "mask", "normal", "scalar")
_BACKGROUND = 32  # grey level around tiles and behind labels
_LABEL_HEIGHT = 20  # px strip under each tile when labels are given
_MARGIN = 2  # px between a tile's border and its image
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def infer_kind(image: np.ndarray) -> str:
    """Guess how to display an image: one of DISPLAY_KINDS.

    bool -> "mask"; one float channel -> "scalar"; float with 3 channels and any value below 0 ->
    "normal"; everything else (uint8, float colours in [0, 1], RGBA) -> "color".
    """
    image = np.asarray(image)
    if image.dtype == bool:
        return "mask"
    channels = 1 if image.ndim == 2 else image.shape[-1]
    if np.issubdtype(image.dtype, np.floating):
        if channels == 1:
            return "scalar"
        if channels == 3 and np.any(image < 0.0):
            return "normal"
    return "color"


def to_display(image: np.ndarray, kind: str | None = None) -> np.ndarray:
    """Convert one image to a displayable sRGB uint8 picture.

    image : (H, W), (H, W, 1), (H, W, 3) or (H, W, 4); bool, uint8, uint16 or float
    kind  : one of DISPLAY_KINDS, or None to use `infer_kind`
        "color"  : float is linear [0, 1] (sRGB-encoded here); uint8/uint16 is already sRGB;
                   RGBA is composited over mid grey
        "mask"   : white where the value is True / non-zero, black elsewhere
        "normal" : unit vectors in [-1, 1] shown as (n + 1) / 2, no gamma
        "scalar" : one channel; values in [0, 1] are grey levels as they are, any other range is
                   stretched from its minimum to its maximum
    NaN and inf show black. Returns (H, W, 3) uint8.
    """
    image = np.asarray(image)
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (3, 4)):
        raise ValueError(
            f"image must be (H, W), (H, W, 1), (H, W, 3) or (H, W, 4), got {image.shape}: "
            "pass one image at a time (index a batch first)"
        )
    kind = infer_kind(image) if kind is None else kind
    if kind not in DISPLAY_KINDS:
        raise ValueError(f"kind must be one of {DISPLAY_KINDS} or None, got {kind!r}")

    if kind == "mask":
        shown = (np.nan_to_num(image.astype(np.float64)) != 0).astype(np.float64)
        if shown.ndim == 3:
            shown = shown.max(axis=2)
    elif kind == "normal":
        if image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"normals must be (H, W, 3), got {image.shape}")
        shown = (image.astype(np.float64) + 1.0) / 2.0
    elif kind == "scalar":
        if image.ndim != 2:
            raise ValueError(f"a scalar image must have one channel, got {image.shape}")
        shown = _stretch(image.astype(np.float64))
    elif image.dtype in (np.uint8, np.uint16):
        shown = image.astype(np.float64) / np.iinfo(image.dtype).max
    elif np.issubdtype(image.dtype, np.floating):
        shown = image.astype(np.float64)
        if shown.ndim == 2:
            shown = linear_to_srgb(shown)
        else:
            shown[:, :, :3] = linear_to_srgb(shown[:, :, :3])
    else:
        raise ValueError(
            f"colour images must be float (linear) or uint8/uint16 (sRGB), got {image.dtype}"
        )
    if shown.ndim == 3 and shown.shape[2] == 4:
        alpha = np.clip(shown[:, :, 3:], 0.0, 1.0)
        shown = shown[:, :, :3] * alpha + 0.5 * (1.0 - alpha)
    if shown.ndim == 2:
        shown = np.repeat(shown[:, :, None], 3, axis=2)
    shown = np.where(np.isfinite(shown), shown, 0.0)
    return np.round(np.clip(shown, 0.0, 1.0) * 255.0).astype(np.uint8)


def contact_sheet(
    images: Sequence[np.ndarray],
    labels: Sequence[str] | None = None,
    cols: int | None = None,
    tile: int = 160,
    kinds: Sequence[str | None] | None = None,
) -> np.ndarray:
    """Lay images out on a grid of square tiles, each with an optional label underneath.

    images : n images as accepted by `to_display` (sizes may differ); each is scaled to fit its
             tile keeping its aspect ratio (nearest-neighbour when enlarged, area when shrunk)
    labels : n strings drawn under the tiles, or None for no label strips
    cols   : tiles per row; None picks ceil(sqrt(n))
    tile   : tile side in pixels (at least 16)
    kinds  : n display kinds (see `to_display`; None entries are inferred), or None to infer all
    Returns (rows * (tile + L), cols * tile, 3) uint8 with rows = ceil(n / cols) and L = 20 when
    labels are given, else 0.
    """
    n = len(images)
    if n == 0:
        raise ValueError("contact_sheet needs at least one image, got none")
    if labels is not None and len(labels) != n:
        raise ValueError(f"labels must name each of the {n} images, got {len(labels)} labels")
    if kinds is not None and len(kinds) != n:
        raise ValueError(f"kinds must give one kind per image ({n}), got {len(kinds)}")
    if tile < 16:
        raise ValueError(f"tile must be at least 16 px, got {tile}")
    cols = int(np.ceil(np.sqrt(n))) if cols is None else int(cols)
    if cols < 1:
        raise ValueError(f"cols must be at least 1, got {cols}")
    rows = -(-n // cols)
    label_h = _LABEL_HEIGHT if labels is not None else 0
    cell_h = tile + label_h
    sheet = np.full((rows * cell_h, cols * tile, 3), _BACKGROUND, dtype=np.uint8)

    for k, image in enumerate(images):
        top, left = (k // cols) * cell_h, (k % cols) * tile
        picture = _fit(to_display(image, None if kinds is None else kinds[k]), tile - 2 * _MARGIN)
        h, w = picture.shape[:2]
        y, x = top + (tile - h) // 2, left + (tile - w) // 2
        sheet[y : y + h, x : x + w] = picture
        if labels is not None:
            _draw_label(sheet, str(labels[k]), top + tile, left, tile)
    return sheet


def save_png(path: str | os.PathLike, image: np.ndarray) -> Path:
    """Write an 8- or 16-bit PNG atomically (temporary file in the same folder, then rename).

    image : (H, W), (H, W, 3) or (H, W, 4) uint8 or uint16, RGB(A) order, already display-encoded
            (use `to_display` for float images)
    Creates the parent folder. Returns the path written.
    """
    image = np.asarray(image)
    if image.dtype not in (np.uint8, np.uint16):
        raise ValueError(
            f"save_png writes uint8 or uint16 pixels, got {image.dtype}: "
            "convert float images with to_display(image) first"
        )
    if image.ndim == 3 and image.shape[2] == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    elif image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_RGBA2BGRA)
    elif image.ndim != 2:
        raise ValueError(f"image must be (H, W), (H, W, 3) or (H, W, 4), got {image.shape}")
    ok, encoded = cv2.imencode(".png", np.ascontiguousarray(image))
    if not ok:
        raise RuntimeError(f"OpenCV could not encode a {image.shape} {image.dtype} image as PNG")
    return _write_atomic(Path(path), encoded.tobytes())


def loss_plot(
    path: str | os.PathLike,
    curves: Mapping[str, tuple[np.ndarray, np.ndarray]],
    *,
    title: str = "",
    xlabel: str = "step",
    ylabel: str = "loss",
) -> Path:
    """Plot named curves on one set of axes and save the figure as PNG (matplotlib, Agg canvas).

    curves : name -> (steps, values), each a 1-D sequence of equal length (NaNs are gaps)
    The y axis is logarithmic when every finite value is positive, linear otherwise.
    Returns the path written.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if not curves:
        raise ValueError("curves is empty: pass {name: (steps, values)} with at least one curve")
    checked = {}
    for name, (steps, values) in curves.items():
        steps, values = np.asarray(steps, dtype=np.float64), np.asarray(values, dtype=np.float64)
        if steps.ndim != 1 or steps.shape != values.shape:
            raise ValueError(
                f"curve {name!r} must be two 1-D arrays of one length, got steps {steps.shape} "
                f"and values {values.shape}"
            )
        checked[name] = (steps, values)

    figure = Figure(figsize=(6.4, 4.0), dpi=100)
    FigureCanvasAgg(figure)
    axes = figure.add_subplot()
    for name, (steps, values) in checked.items():
        axes.plot(steps, values, label=name, linewidth=1.2)
    finite = np.concatenate([v[np.isfinite(v)] for _, v in checked.values()])
    if finite.size and finite.min() > 0:
        axes.set_yscale("log")
    axes.set_xlabel(xlabel)
    axes.set_ylabel(ylabel)
    if title:
        axes.set_title(title)
    axes.grid(True, alpha=0.3)
    axes.legend()
    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png")
    return _write_atomic(Path(path), buffer.getvalue())


def bar_chart(
    path: str | os.PathLike,
    table: Mapping[str, Mapping[str, float]],
    metrics: Sequence[str],
    *,
    title: str = "",
) -> Path:
    """One panel per metric, one bar per method (NaN bars left out); saved as PNG.

    table   : method -> {metric: value}
    metrics : which metrics to plot, in order
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    methods = list(table)
    if not methods or not metrics:
        raise ValueError("bar_chart needs at least one method and one metric")
    figure = Figure(figsize=(3.0 * len(metrics), 3.2), dpi=100)
    FigureCanvasAgg(figure)
    for k, metric in enumerate(metrics):
        axes = figure.add_subplot(1, len(metrics), k + 1)
        values = [float(table[m].get(metric, np.nan)) for m in methods]
        shown = [i for i, v in enumerate(values) if np.isfinite(v)]
        axes.bar([methods[i] for i in shown], [values[i] for i in shown], color="#4a7bb7")
        axes.set_title(metric)
        axes.tick_params(axis="x", labelrotation=45, labelsize=8)
        axes.grid(True, axis="y", alpha=0.3)
    if title:
        figure.suptitle(title)
    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png")
    return _write_atomic(Path(path), buffer.getvalue())


def save_gif(path: str | os.PathLike, frames: Sequence[np.ndarray], fps: float = 12.0) -> Path:
    """An animated GIF (looping) of display frames, e.g. a turntable.

    frames : (H, W, 3) uint8 sRGB images of one size
    """
    from PIL import Image

    if not frames:
        raise ValueError("save_gif needs at least one frame")
    images = [Image.fromarray(np.asarray(f, dtype=np.uint8)) for f in frames]
    buffer = io.BytesIO()
    images[0].save(buffer, format="GIF", save_all=True, append_images=images[1:],
                   duration=round(1000 / fps), loop=0, optimize=False)
    return _write_atomic(Path(path), buffer.getvalue())


def save_mp4(path: str | os.PathLike, frames: Sequence[np.ndarray], fps: float = 12.0) -> Path:
    """An H.264 MP4 (yuv420p, plays in browsers and players) of display frames, through the
    ffmpeg binary imageio-ffmpeg ships; written to a temporary name, then renamed.

    frames : (H, W, 3) uint8 sRGB images of one size (odd sides are padded by one black pixel,
             which H.264 in yuv420p needs)
    """
    import imageio_ffmpeg

    if not frames:
        raise ValueError("save_mp4 needs at least one frame")
    images = [np.asarray(f, dtype=np.uint8) for f in frames]
    if len({f.shape for f in images}) > 1 or images[0].ndim != 3 or images[0].shape[2] != 3:
        raise ValueError(f"save_mp4 needs (H, W, 3) frames of one size, got "
                         f"{sorted({f.shape for f in images})}")
    h, w = images[0].shape[:2]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, temp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".mp4")
    os.close(fd)
    try:
        writer = imageio_ffmpeg.write_frames(
            temp, (w + w % 2, h + h % 2), fps=fps, codec="libx264", pix_fmt_out="yuv420p",
            macro_block_size=1, quality=8, ffmpeg_log_level="error")
        writer.send(None)
        for f in images:
            writer.send(np.ascontiguousarray(np.pad(f, ((0, h % 2), (0, w % 2), (0, 0)))))
        writer.close()
        os.replace(temp, path)
    except BaseException:
        Path(temp).unlink(missing_ok=True)
        raise
    return path


@dataclass(frozen=True)
class _Block:
    """One element of an HtmlReport, in order: its kind and its already-escaped HTML or data."""

    kind: str  # "html" | "image"
    html: str = ""
    picture: np.ndarray | None = None  # "image" from an array: uint8 (H, W, 3)
    source: Path | None = None  # "image" from a file
    caption: str = ""


class HtmlReport:
    """A report a person opens: headings, paragraphs, images and tables in one folder.

    Build it in order, then `write(folder)`: the folder gets `index.html` plus every image next to
    it (arrays saved as PNG, files copied), linked by relative names, so the folder can be moved
    or archived as it is.
    """

    def __init__(self, title: str) -> None:
        self.title = str(title)
        self._blocks: list[_Block] = []

    def heading(self, text: str, level: int = 2) -> None:
        """A section heading; level 2..4 (level 1 is the title)."""
        if level not in (2, 3, 4):
            raise ValueError(f"heading level must be 2, 3 or 4 (1 is the title), got {level}")
        self._blocks.append(_Block("html", f"<h{level}>{html.escape(str(text))}</h{level}>"))

    def text(self, text: str) -> None:
        """A paragraph of plain text (escaped; blank lines start new paragraphs)."""
        for paragraph in re.split(r"\n\s*\n", str(text).strip()):
            self._blocks.append(_Block("html", f"<p>{html.escape(paragraph)}</p>"))

    def image(
        self, image: str | os.PathLike | np.ndarray, caption: str = "", kind: str | None = None
    ) -> None:
        """A figure: an existing image or MP4 file (copied at write time; a video plays in the
        page) or an array (anything `to_display` accepts, with its `kind`; converted now and
        saved as PNG at write time)."""
        if isinstance(image, np.ndarray):
            picture = to_display(image, kind)
            self._blocks.append(_Block("image", picture=picture, caption=str(caption)))
            return
        source = Path(image)
        if not source.is_file():
            raise FileNotFoundError(
                f"report image {source} does not exist: pass an existing image file or an array"
            )
        self._blocks.append(_Block("image", source=source, caption=str(caption)))

    def table(
        self, rows: Sequence[Sequence[object]], columns: Sequence[str], caption: str = "",
        bold: Collection[tuple[int, int]] = (),
    ) -> None:
        """A table: one header row of column names, then rows of cells (floats shown to 4
        significant digits, None as an empty cell); the cells at `bold`'s (row, column) indices
        in bold (the best of a column, say)."""
        columns = [str(c) for c in columns]
        for k, row in enumerate(rows):
            if len(row) != len(columns):
                raise ValueError(
                    f"table row {k} has {len(row)} cells, expected {len(columns)} (one per column "
                    f"{columns})"
                )
        head = "".join(f"<th>{html.escape(c)}</th>" for c in columns)
        bold = set(bold)
        body = "".join(
            "<tr>" + "".join(
                f"<td><strong>{html.escape(_cell(v))}</strong></td>" if (k, c) in bold
                else f"<td>{html.escape(_cell(v))}</td>" for c, v in enumerate(row)) + "</tr>"
            for k, row in enumerate(rows)
        )
        cap = f"<caption>{html.escape(str(caption))}</caption>" if caption else ""
        self._blocks.append(
            _Block(
                "html", f"<table>{cap}<thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"
            )
        )

    def write(self, directory: str | os.PathLike) -> Path:
        """Write `index.html` and its images into `directory` (created if needed); returns the
        path of `index.html`, written last so a finished file means a finished report."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        parts = []
        figures = 0
        for block in self._blocks:
            if block.kind == "html":
                parts.append(block.html)
                continue
            figures += 1
            stem = f"figure_{figures:03d}" + (f"_{_slug(block.caption)}" if block.caption else "")
            if block.picture is not None:
                name = stem + ".png"
                save_png(directory / name, block.picture)
            else:
                name = stem + block.source.suffix.lower()
                _copy_atomic(block.source, directory / name)
            caption, link = html.escape(block.caption), html.escape(name)
            shown = (f'<video src="{link}" controls loop autoplay muted playsinline></video>'
                     if name.endswith(".mp4") else f'<img src="{link}" alt="{caption}">')
            parts.append(f'<figure><a href="{link}">{shown}</a><figcaption>{caption}'
                         "</figcaption></figure>")
        title = html.escape(self.title)
        page = (
            '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
            f"<title>{title}</title><style>{_CSS}</style></head>\n<body><h1>{title}</h1>\n"
            + "\n".join(parts)
            + "\n</body></html>\n"
        )
        return _write_atomic(directory / "index.html", page.encode("utf-8"))


_CSS = (
    "body{font-family:system-ui,sans-serif;max-width:1200px;margin:2em auto;padding:0 1em;"
    "color:#222}figure{display:inline-block;margin:0.5em;vertical-align:top}"
    "img,video{max-width:100%;border:1px solid #ccc}"
    "figcaption{font-size:0.9em;color:#555}table{border-collapse:collapse;margin:1em 0}"
    "th,td{border:1px solid #ccc;padding:0.3em 0.7em;text-align:right}"
    "th{background:#f0f0f0}td:first-child,th:first-child{text-align:left}"
    "caption{caption-side:bottom;font-size:0.9em;color:#555}"
)


def _stretch(values: np.ndarray) -> np.ndarray:
    """(H, W) float -> (H, W) float in [0, 1]: as is when the finite values lie in [0, 1],
    else min-max stretched (a constant image shows mid grey)."""
    finite = values[np.isfinite(values)]
    if finite.size == 0 or (finite.min() >= 0.0 and finite.max() <= 1.0):
        return values
    low, high = finite.min(), finite.max()
    if high == low:
        return np.where(np.isfinite(values), 0.5, values)
    return (values - low) / (high - low)


def _fit(picture: np.ndarray, side: int) -> np.ndarray:
    """(h, w, 3) uint8 -> scaled to fit a side x side box, aspect kept."""
    h, w = picture.shape[:2]
    scale = side / max(h, w)
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    interpolation = cv2.INTER_NEAREST if scale >= 1.0 else cv2.INTER_AREA
    return cv2.resize(picture, size, interpolation=interpolation)


def _draw_label(sheet: np.ndarray, text: str, top: int, left: int, width: int) -> None:
    """Draw text centred in the label strip at (top, left), shrunk then cut to fit the width."""
    text = text.encode("ascii", "replace").decode("ascii")
    room = width - 2 * _MARGIN
    scale = 0.4
    while scale > 0.3 and cv2.getTextSize(text, _FONT, scale, 1)[0][0] > room:
        scale -= 0.02
    while len(text) > 1 and cv2.getTextSize(text, _FONT, scale, 1)[0][0] > room:
        text = text[:-4] + "..." if len(text) > 4 else text[:-1]
    (text_w, text_h), _ = cv2.getTextSize(text, _FONT, scale, 1)
    origin = (left + (width - text_w) // 2, top + (_LABEL_HEIGHT + text_h) // 2)
    cv2.putText(sheet, text, origin, _FONT, scale, (230, 230, 230), 1, cv2.LINE_AA)


def _cell(value: object) -> str:
    """Table cell text: floats to 4 significant digits, None empty."""
    if value is None:
        return ""
    if isinstance(value, float | np.floating):
        return f"{float(value):.4g}"
    return str(value)


def _slug(text: str) -> str:
    """A short file-name-safe version of a caption."""
    return re.sub(r"[^a-z0-9]+", "_", text.lower()).strip("_")[:40]


def _write_atomic(path: Path, data: bytes) -> Path:
    """Write bytes to a temporary file next to `path`, then rename it over `path`."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, temp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(temp, path)
    except BaseException:
        Path(temp).unlink(missing_ok=True)
        raise
    return path


def _copy_atomic(source: Path, target: Path) -> None:
    """Copy a file to a temporary name next to `target`, then rename it over `target`."""
    fd, temp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    os.close(fd)
    try:
        shutil.copyfile(source, temp)
        os.replace(temp, target)
    except BaseException:
        Path(temp).unlink(missing_ok=True)
        raise
