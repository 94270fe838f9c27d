"""The prepared-mesh artifact: what `prepare_mesh` writes and every later stage reads.

A folder with three files:
- `arrays.npz`  : every array (working mesh, maps, transform, textures, original parts), one
                  `.npy` member per array in sorted name order, stored uncompressed with fixed zip
                  timestamps, so identical input gives identical bytes;
- `prepared.json`: the tile table, part names and frame metadata;
- `report.json` : the preparation report (for people; also read back).
"""

from __future__ import annotations

import json
import os
import zipfile
from pathlib import Path

import numpy as np

from stages.geometry.mesh import Mesh
from stages.geometry.prepare import OriginalPart, PreparedMesh, Tile
from stages.io.atomic import atomic_path

FORMAT = "gloss.prepared_mesh"
VERSION = 1
_ZIP_TIME = (1980, 1, 1, 0, 0, 0)  # the earliest time zip can store


def save_prepared(path_dir: str | os.PathLike, prepared: PreparedMesh) -> None:
    """Write `prepared` into the folder `path_dir` (created if missing)."""
    folder = Path(path_dir)
    folder.mkdir(parents=True, exist_ok=True)
    arrays = {
        "mesh_vertices": prepared.mesh.vertices,
        "mesh_faces": prepared.mesh.faces,
        "mesh_uv": prepared.mesh.uv,
        "source_part": prepared.source_part,
        "source_face": prepared.source_face,
        "transform": prepared.transform,
    }
    if prepared.mesh.normal_map is not None:
        arrays["mesh_normal_map"] = prepared.mesh.normal_map
    if prepared.texture is not None:
        arrays["texture"] = prepared.texture
    for i, part in enumerate(prepared.parts):
        for name in ("vertices", "faces", "uv", "face_tile"):
            arrays[f"part{i}_{name}"] = getattr(part, name)
    _write_npz(folder / "arrays.npz", arrays)
    metadata = {
        "format": FORMAT,
        "version": VERSION,
        "up_axis": prepared.up_axis,
        "meters_per_unit": prepared.meters_per_unit,
        "texture_size": prepared.texture_size,
        "parts": [{"material": p.material, "unwrapped": p.unwrapped} for p in prepared.parts],
        "tiles": [
            {
                "material": t.material,
                "udim": t.udim,
                "udim_set": t.udim_set,
                "offset": list(t.offset),
                "scale": t.scale,
                "has_texture": t.has_texture,
                "has_normal_map": t.has_normal_map,
            }
            for t in prepared.tiles
        ],
    }
    _write_json(folder / "prepared.json", metadata)
    _write_json(folder / "report.json", prepared.report)


def load_prepared(path_dir: str | os.PathLike) -> PreparedMesh:
    """Read a folder written by `save_prepared`."""
    folder = Path(path_dir)
    meta_path = folder / "prepared.json"
    if not meta_path.is_file():
        raise FileNotFoundError(
            f"{folder} holds no prepared mesh ({meta_path.name} missing): run the prepare_mesh "
            "stage first"
        )
    metadata = json.loads(meta_path.read_text())
    if metadata.get("format") != FORMAT or metadata.get("version") != VERSION:
        raise ValueError(
            f"{meta_path} is {metadata.get('format')} version {metadata.get('version')}, expected "
            f"{FORMAT} version {VERSION}: re-run prepare_mesh with this version of the pipeline"
        )
    with np.load(folder / "arrays.npz", allow_pickle=False) as npz:
        arrays = {name: npz[name] for name in npz.files}
    mesh = Mesh(
        arrays["mesh_vertices"],
        arrays["mesh_faces"],
        arrays["mesh_uv"],
        arrays.get("mesh_normal_map"),
    )
    parts = tuple(
        OriginalPart(
            p["material"],
            arrays[f"part{i}_vertices"],
            arrays[f"part{i}_faces"],
            arrays[f"part{i}_uv"],
            arrays[f"part{i}_face_tile"],
            p["unwrapped"],
        )
        for i, p in enumerate(metadata["parts"])
    )
    tiles = tuple(
        Tile(
            t["material"],
            t["udim"],
            t["udim_set"],
            tuple(t["offset"]),
            t["scale"],
            t["has_texture"],
            t["has_normal_map"],
        )
        for t in metadata["tiles"]
    )
    return PreparedMesh(
        mesh,
        parts,
        tiles,
        arrays["source_part"],
        arrays["source_face"],
        arrays["transform"],
        arrays.get("texture"),
        metadata["up_axis"],
        metadata["meters_per_unit"],
        json.loads((folder / "report.json").read_text()),
        metadata["texture_size"],
    )


def _write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """np.savez-compatible archive with fixed member order and timestamps."""
    with atomic_path(path) as tmp, zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED) as archive:
        for name in sorted(arrays):
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_TIME)
            info.external_attr = 0o644 << 16
            with archive.open(info, "w", force_zip64=True) as member:
                array = np.ascontiguousarray(arrays[name])
                np.lib.format.write_array(member, array, allow_pickle=False)


def _write_json(path: Path, data: dict) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
