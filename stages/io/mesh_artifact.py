"""The prepared-mesh artifact: what `prepare_mesh` writes and every later stage reads.

A folder with three files:
- `arrays.npz`  : every array (working mesh, maps, transform, textures, original parts), one
                  `.npy` member per array in sorted name order, stored uncompressed with fixed zip
                  timestamps, so identical input gives identical bytes;
- `prepared.json`: the tile table, part names and frame metadata;
- `report.json` : the preparation report (for people; also read back).
"""

from __future__ import annotations

import os
from pathlib import Path

from stages.geometry.mesh import Mesh
from stages.geometry.prepare import OriginalPart, PreparedMesh, Tile
from stages.io.artifacts import read_json, read_npz, read_versioned_json, write_json, write_npz

FORMAT = "gloss.prepared_mesh"
VERSION = 1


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
    write_npz(folder / "arrays.npz", arrays)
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
    write_json(folder / "prepared.json", metadata)
    write_json(folder / "report.json", prepared.report)


def load_prepared(path_dir: str | os.PathLike) -> PreparedMesh:
    """Read a folder written by `save_prepared`."""
    folder = Path(path_dir)
    metadata = read_versioned_json(folder / "prepared.json", FORMAT, VERSION, "prepared mesh",
                                   "prepare_mesh")
    arrays = read_npz(folder / "arrays.npz")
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
        read_json(folder / "report.json"),
        metadata["texture_size"],
    )
