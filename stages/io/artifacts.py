"""Artifact files stages hand each other: deterministic JSON and npz writers, versioned
format headers, cameras, view splits, per-view indexes.

Camera ids are "view-0000", "view-0001", ... in the order of cameras.json.
"""

from __future__ import annotations

import json
import os
import zipfile
from pathlib import Path

import numpy as np

from stages.geometry.cameras import Camera
from stages.io.atomic import atomic_path


def view_id(index: int) -> str:
    return f"view-{index:04d}"


def write_json(path: str | os.PathLike, value: object) -> None:
    """Deterministic JSON (sorted keys, fixed indentation), written atomically."""
    with atomic_path(path) as tmp:
        Path(tmp).write_text(json.dumps(value, indent=1, sort_keys=True) + "\n")


def read_json(path: str | os.PathLike) -> dict:
    return json.loads(Path(path).read_text())


_ZIP_TIME = (1980, 1, 1, 0, 0, 0)  # the earliest time zip can store


def write_npz(path: str | os.PathLike, arrays: dict[str, np.ndarray]) -> None:
    """An np.savez-compatible archive with sorted members and fixed timestamps, written
    atomically: equal arrays give equal bytes (np.savez stamps the current time)."""
    with atomic_path(path) as tmp, zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED) as archive:
        for name in sorted(arrays):
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_TIME)
            info.external_attr = 0o644 << 16
            with archive.open(info, "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.ascontiguousarray(arrays[name]),
                                          allow_pickle=False)


def read_npz(path: str | os.PathLike) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as npz:
        return {name: npz[name] for name in npz.files}


def read_versioned_json(path: str | os.PathLike, fmt: str, version: int, what: str,
                        producer: str) -> dict:
    """A JSON header {"format", "version", ...} checked against what this code reads; the errors
    name the artifact (`what`, e.g. "model") and the stage that makes it."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path.parent} holds no {what} ({path.name} missing): run the "
                                f"{producer} stage")
    meta = read_json(path)
    if meta.get("format") != fmt or meta.get("version") != version:
        raise ValueError(f"{path} is {meta.get('format')} version {meta.get('version')}, "
                         f"expected {fmt} version {version}: re-run {producer} with this version "
                         "of the pipeline")
    return meta


def write_cameras(path: str | os.PathLike, cameras: dict[str, Camera]) -> None:
    write_json(path, {"cameras": [{"id": k, **c.to_dict()} for k, c in cameras.items()]})


def read_cameras(path: str | os.PathLike) -> dict[str, Camera]:
    """cameras.json -> {camera id: Camera}, in file order."""
    data = read_json(path)
    out = {}
    for entry in data["cameras"]:
        entry = dict(entry)
        cam_id = entry.pop("id")
        out[cam_id] = Camera.from_dict(entry)
    return out


def read_split(path: str | os.PathLike) -> dict[str, list[str]]:
    """split.json -> {"train": [ids], "eval": [ids], "test": [ids]}."""
    split = read_json(path)
    missing = {"train", "eval", "test"} - set(split)
    if missing:
        raise ValueError(f"{path} lacks the split(s) {sorted(missing)}: re-run sample_cameras")
    return split


def index_views(folder: str | os.PathLike) -> list[str]:
    """The view ids an index.json in `folder` lists (generate_views, delight, backproject)."""
    index = Path(folder) / "index.json"
    if not index.is_file():
        raise FileNotFoundError(f"{folder} has no index.json: it is not a per-view artifact")
    return list(read_json(index)["views"])
