"""Small artifact files stages hand each other: cameras, view splits, per-view indexes.

Camera ids are "view-0000", "view-0001", ... in the order of cameras.json.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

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
