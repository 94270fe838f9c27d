"""Upstream artifacts in the formats of .notes/formats.md, written for the stage tests: a
prepared mesh, one view's partial texture, its de-lit image, the split and the cameras."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from stages.geometry.mesh import Mesh
from stages.geometry.prepare import SourceMesh, SourcePart, prepare_mesh
from stages.geometry.raycast import RayCaster
from stages.geometry.sampling import sample_global_cameras
from stages.io.images import write_png
from stages.io.mesh_artifact import load_prepared, save_prepared
from tests.apps.scenes import one_view, true_texture

VIEW = "view-0002"


def write_prepared(folder: Path, mesh: Mesh, texture: np.ndarray | None, size: int) -> Mesh:
    """prepare_mesh's artifact of `mesh` (with `texture` as its ground truth); returns the
    working mesh as later stages load it."""
    base_color = {} if texture is None else {1001: texture}
    part = SourcePart("surface", mesh.vertices, mesh.faces, mesh.uv, base_color=base_color)
    save_prepared(folder, prepare_mesh(SourceMesh("test mesh", (part,)), texture_size=size))
    return load_prepared(folder).mesh


def write_view_artifacts(root: Path, mesh: Mesh, size: int) -> dict[str, Path]:
    """backproject.partial_textures, sample_cameras.split and .cameras for one test view of
    `mesh` textured with `true_texture(size)`; returns the paths by input name."""
    caster = RayCaster(mesh)
    texture = true_texture(size)
    camera = sample_global_cameras(1, np.random.default_rng(0), resolution=192)[0]
    view = one_view(mesh, caster, texture, seed=0, resolution=192)
    partial = root / "partial_textures"
    (partial / VIEW).mkdir(parents=True)
    write_png(partial / VIEW / "texture.png", view.texture, bits=16)
    write_png(partial / VIEW / "alpha.png", view.alpha, srgb=False)
    np.save(partial / VIEW / "face_weights.npy", view.face_weights.astype(np.float32))
    (partial / "index.json").write_text(json.dumps({"views": [VIEW], "texture_size": size}))
    split = root / "split.json"
    split.write_text(json.dumps({"train": ["view-0000"], "eval": ["view-0001"], "test": [VIEW]}))
    cameras = root / "cameras.json"
    entries = [{"id": f"view-{i:04d}", **camera.to_dict()} for i in range(3)]
    cameras.write_text(json.dumps({"cameras": entries}))
    return {"partial_textures": partial, "split": split, "cameras": cameras}


def write_view_image(folder: Path, mesh: Mesh, size: int) -> None:
    """delight.delit_views of the test view of `write_view_artifacts`: `<VIEW>/albedo.png`
    (16-bit sRGB, the view's albedo image at its camera's 192 px) and index.json."""
    view = one_view(mesh, RayCaster(mesh), true_texture(size), seed=0, resolution=192)
    (folder / VIEW).mkdir(parents=True)
    write_png(folder / VIEW / "albedo.png", view.image, bits=16)
    (folder / "index.json").write_text(json.dumps({"views": [VIEW], "dropped": {}}))
