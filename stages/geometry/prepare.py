"""Mesh preparation: checks, normalisation into the unit cube, and the UV policy.

`prepare_mesh(SourceMesh) -> PreparedMesh` turns what a mesh file holds (parts = material groups /
primitives, in the user's frame) into the *working* mesh every later stage uses, and keeps the
user's original topology for export.

Frames: the user's frame is the file's (after USD world transforms). The working frame is the
unit cube centred at the origin, +Y up: p_work = s * (R p_user - c), with R the rotation that
brings the file's up axis to +Y. `PreparedMesh.transform` (4, 4) maps working -> user.

UV policy (what is found goes into `PreparedMesh.report`):
- A mesh's own UVs are kept exactly. With one tile (one material, no UDIM) the working uv is
  bit-identical to the input uv.
- UVs outside [0, 1] are used as given: texture lookups wrap (REPEAT, glTF's default sampler).
  They are counted.
- Mirrored charts (negative UV area) and overlapping charts are kept and counted; overlap is the
  fraction of covered texels covered more than once, at `raster_resolution`.
- Several materials and UDIM tiles: each (material, UDIM tile) is one tile of the working atlas, a
  cell of a grid in [0, 1]^2: working uv = offset + scale * (uv - tile origin). Cells have a gutter
  sized to the largest overshoot of tile-local UVs past [0, 1] (at most 1/4), filled with the
  tile's texture wrapped around, so small overshoots still sample their own tile. Textures are
  composited into the atlas; export maps back (original UVs, one texture per tile).
  A part is UDIM when its loader found a UDIM texture set, or when it has no texture and every
  face lies inside one unit UV tile while more than one tile is used.
- A part without UVs is unwrapped with xatlas (`stages.geometry.unwrap`); the unwrapped mesh (split
  along the new seams) becomes that part's original topology for export.
- Degenerate faces (repeated corners or no area) are dropped from the working mesh and counted;
  the original topology keeps them.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from stages.geometry.mesh import Mesh
from stages.geometry.unwrap import unwrap

UDIM_FIRST = 1001
MAX_GUTTER = 0.25  # largest tile-local UV overshoot past [0, 1] a multi-tile atlas absorbs
_FILTER_PAD_PX = 2  # texels kept around every tile for bilinear filtering and seam dilation
_DEGENERATE_AREA = 1e-14  # relative to the squared bounding-box diagonal


class MeshError(ValueError):
    """A mesh that cannot be prepared; the message names the mesh and the fix."""


@dataclass(frozen=True, eq=False)
class SourcePart:
    """One part of a mesh as loaded: a material group, glTF primitive or USD mesh (subset).

    material   : material name (parts sharing a material share its UV space and textures)
    vertices   : (V, 3) float64, user's frame
    faces      : (F, 3) int64 triangles, counter-clockwise seen from outside
    uv         : (V, 2) float64 (OBJ convention, v = 0 at the bottom image row) or None
    base_color : UDIM tile number -> (H, W, 3) float32 linear albedo; a plain (non-UDIM) texture
                 is tile 1001
    normal_map : UDIM tile number -> (H, W, 3) float32 tangent-space normals in [-1, 1]
    udim       : the textures are a UDIM set (one image per unit UV tile)
    """

    material: str
    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None = None
    base_color: Mapping[int, np.ndarray] = field(default_factory=dict)
    normal_map: Mapping[int, np.ndarray] = field(default_factory=dict)
    udim: bool = False

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices, dtype=np.float64)
        f = np.asarray(self.faces, dtype=np.int64)
        v, f = (a.reshape(0, 3) if a.size == 0 else a for a in (v, f))
        if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(
                f"part {self.material!r}: vertices must be (V, 3) and faces (F, 3) triangles, got "
                f"{v.shape} and {f.shape}: triangulate polygons first"
            )
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)
        if self.uv is not None:
            uv = np.asarray(self.uv, dtype=np.float64)
            if uv.shape != (len(v), 2):
                raise ValueError(
                    f"part {self.material!r}: uv must be (V, 2) = ({len(v)}, 2), got {uv.shape}: "
                    "give one UV per vertex (split vertices at UV seams)"
                )
            object.__setattr__(self, "uv", uv)
        for name in ("base_color", "normal_map"):
            images = {}
            for tile, img in getattr(self, name).items():
                img = np.asarray(img, dtype=np.float32)
                if img.ndim != 3 or img.shape[2] != 3:
                    raise ValueError(
                        f"part {self.material!r}: {name} tile {tile} must be (H, W, 3), got "
                        f"{img.shape}"
                    )
                images[int(tile)] = img
            object.__setattr__(self, name, images)


@dataclass(frozen=True, eq=False)
class SourceMesh:
    """A mesh as a file (or a procedural generator) gives it.

    name            : the file path or a description, used in every message
    parts           : the parts, in the file's order
    up_axis         : "Y" or "Z", the file's up axis (USD stages may be Z-up)
    meters_per_unit : the file's unit (written back on export)
    notes           : what the loader skipped or could not find (copied into the report)
    """

    name: str
    parts: tuple[SourcePart, ...]
    up_axis: str = "Y"
    meters_per_unit: float = 1.0
    notes: tuple[str, ...] = ()


@dataclass(frozen=True, eq=False)
class OriginalPart:
    """A part in the user's topology, frame and UVs, as export writes it back.

    material  : material name
    vertices  : (V, 3) float64, user's frame
    faces     : (F, 3) int64, degenerate faces included
    uv        : (V, 2) float64, as loaded (or as unwrapped when `unwrapped`)
    face_tile : (F,) int64 index into `PreparedMesh.tiles`
    unwrapped : the part had no UVs; vertices/faces/uv come from xatlas
    """

    material: str
    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    face_tile: np.ndarray
    unwrapped: bool


@dataclass(frozen=True)
class Tile:
    """One (material, UDIM tile) of the working atlas.

    working uv = offset + scale * (uv - origin), origin = the tile's integer UV corner.
    """

    material: str
    udim: int
    udim_set: bool  # the material is UDIM-tiled (export names its textures <name>.<udim>)
    offset: tuple[float, float]
    scale: float
    has_texture: bool
    has_normal_map: bool

    @property
    def origin(self) -> tuple[int, int]:
        """Integer UV corner of the tile: udim = 1001 + u + 10 v."""
        return ((self.udim - UDIM_FIRST) % 10, (self.udim - UDIM_FIRST) // 10)

    def to_working(self, uv: np.ndarray) -> np.ndarray:
        """uv : (n, 2) float64 original -> (n, 2) float64 working atlas uv."""
        return np.asarray(self.offset) + self.scale * (uv - np.asarray(self.origin, np.float64))


@dataclass(frozen=True, eq=False)
class PreparedMesh:
    """The working mesh, the user's original topology, and the maps between them.

    mesh         : working `Mesh` (unit cube, +Y up, uv in the working atlas, optional normal map)
    parts        : original parts (user's frame and UVs)
    tiles        : the tile table (one tile: identity mapping)
    source_part  : (F_w,) int64, part of each working face
    source_face  : (F_w,) int64, face index within that part
    transform    : (4, 4) float64, working frame -> user's frame
    texture      : (H, W, 3) float32 linear ground-truth albedo in the working atlas, or None
    up_axis, meters_per_unit : the source file's, for export
    report       : JSON-ready dict of what was found (see `prepare_mesh`)
    texture_size : side T of the (T, T) textures later stages make for this mesh (generated
                   views' textures, partial textures, completions)
    """

    mesh: Mesh
    parts: tuple[OriginalPart, ...]
    tiles: tuple[Tile, ...]
    source_part: np.ndarray
    source_face: np.ndarray
    transform: np.ndarray
    texture: np.ndarray | None
    up_axis: str
    meters_per_unit: float
    report: dict
    texture_size: int = 1024

    @cached_property
    def face_tile(self) -> np.ndarray:
        """(F_w,) int64 tile of each working face."""
        per_part = [p.face_tile for p in self.parts]
        offsets = np.cumsum([0] + [len(t) for t in per_part])
        return np.concatenate(per_part)[offsets[self.source_part] + self.source_face]


def check_source(source: SourceMesh) -> None:
    """Raise `MeshError` for input that cannot be textured: no vertices, no faces, NaN or infinite
    vertices or UVs, face indices out of range."""
    name = source.name
    if sum(len(p.vertices) for p in source.parts) == 0:
        raise MeshError(
            f"{name}: the mesh is empty (no vertices): check that the file holds a surface mesh "
            "(not only curves, points or cameras) and that it was exported completely"
        )
    if sum(len(p.faces) for p in source.parts) == 0:
        n = sum(len(p.vertices) for p in source.parts)
        raise MeshError(
            f"{name}: the mesh has {n} vertices but no faces: a point cloud cannot be textured; "
            "export the surface as triangles or polygons"
        )
    for part in source.parts:
        bad = ~np.isfinite(part.vertices).all(axis=1)
        if bad.any():
            raise MeshError(
                f"{name}: {int(bad.sum())} vertices of part {part.material!r} have NaN or infinite "
                f"coordinates (first: vertex {int(np.argmax(bad))}): repair or re-export the mesh"
            )
        if len(part.faces) and (part.faces.min() < 0 or part.faces.max() >= len(part.vertices)):
            raise MeshError(
                f"{name}: part {part.material!r} has faces indexing vertices "
                f"{part.faces.min()}..{part.faces.max()} but only {len(part.vertices)} vertices: "
                "the file is corrupt; re-export it"
            )
        if part.uv is not None and not np.isfinite(part.uv).all():
            raise MeshError(
                f"{name}: part {part.material!r} has NaN or infinite UVs: re-export its UVs, or "
                "remove them to have the mesh unwrapped"
            )


def prepare_mesh(
    source: SourceMesh,
    *,
    texture_size: int = 1024,
    atlas_size: int = 2048,
    raster_resolution: int = 512,
    unwrap_time_limit_s: float = 120.0,
) -> PreparedMesh:
    """Check, normalise and lay out the UVs of a mesh (the module docstring gives the policy).

    texture_size      : side of the textures later stages make for this mesh (recorded)
    atlas_size        : side in texels of a composited multi-tile atlas (a single tile keeps its
                        own texture, unresampled)
    raster_resolution : UV raster side for the coverage and overlap figures of the report
    unwrap_time_limit_s : time limit for xatlas on a part without UVs

    The report holds: faces, vertices, working_faces, working_vertices, degenerate_faces_dropped,
    parts, materials, tiles, unwrapped_parts, uv_charts, uv_coverage, uv_overlap_fraction,
    mirrored_faces, zero_uv_area_faces, uv_out_of_range_vertices, uv_range,
    faces_spanning_tiles, raster_resolution, problems (sentences).
    """
    check_source(source)
    if source.up_axis not in ("Y", "Z"):
        raise MeshError(f"{source.name}: up axis must be 'Y' or 'Z', got {source.up_axis!r}")
    problems = list(source.notes)

    # 1. Parts without UVs are unwrapped; their unwrapped mesh becomes the original topology.
    parts = [p for p in source.parts if len(p.faces)]
    parts, unwrapped = _unwrap_parts(source.name, parts, unwrap_time_limit_s, problems)

    # 2. Tiles: one per (material, UDIM tile), materials in order of appearance.
    tile_keys, udim_materials, part_face_tile = _assign_tiles(parts)

    # 3. Degenerate faces are dropped from the working mesh (the original keeps them).
    all_vertices = np.concatenate([p.vertices for p in parts])
    diagonal = float(np.linalg.norm(all_vertices.max(axis=0) - all_vertices.min(axis=0)))
    if diagonal == 0.0:
        raise MeshError(
            f"{source.name}: all {len(all_vertices)} vertices are at one point: the mesh has no "
            "extent; re-export it"
        )
    keep = [_nondegenerate(p.vertices, p.faces, diagonal) for p in parts]
    n_degenerate = int(sum((~k).sum() for k in keep))
    if n_degenerate == sum(len(k) for k in keep):
        raise MeshError(
            f"{source.name}: all {n_degenerate} faces are degenerate (repeated corners or zero "
            "area): the mesh has no surface to texture"
        )
    if n_degenerate:
        problems.append(
            f"{n_degenerate} degenerate faces (repeated corners or zero area) dropped from the "
            "working mesh; export keeps them"
        )

    # 4. Working faces and vertices: one working vertex per (part, vertex, tile) in use.
    source_part = np.concatenate([np.full(int(k.sum()), i, np.int64) for i, k in enumerate(keep)])
    source_face = np.concatenate([np.flatnonzero(k) for k in keep]).astype(np.int64)
    vertex_global, vertex_tile, working_faces = _working_topology(parts, keep, part_face_tile)
    original_uv = np.concatenate([p.uv for p in parts])[vertex_global]

    # 5. Normalise: rotate the up axis to +Y, centre the bounding box, longest side 1.
    rotation = _up_to_y(source.up_axis)
    rotated = all_vertices[vertex_global] @ rotation.T
    lo, hi = rotated.min(axis=0), rotated.max(axis=0)
    centre, scale = (lo + hi) / 2, 1.0 / float((hi - lo).max())
    transform = np.eye(4)
    transform[:3, :3] = rotation.T / scale
    transform[:3, 3] = rotation.T @ centre

    # 6. Atlas layout, working uv and composited textures.
    tile_local_uv = [
        original_uv[vertex_tile == t] - _udim_origin(udim) for t, (_, udim) in enumerate(tile_keys)
    ]
    tiles, gutter = _layout_tiles(tile_keys, udim_materials, parts, tile_local_uv, atlas_size)
    if len(tiles) == 1:
        working_uv = original_uv.copy()  # bit-identical: no arithmetic on a single tile's uv
    else:
        working_uv = np.empty_like(original_uv)
        for t, tile in enumerate(tiles):
            working_uv[vertex_tile == t] = tile.to_working(original_uv[vertex_tile == t])
    texture = _composite(tiles, tile_keys, parts, "base_color", atlas_size, gutter)
    normal_map = _composite(tiles, tile_keys, parts, "normal_map", atlas_size, gutter)
    mesh = Mesh((rotated - centre) * scale, working_faces, working_uv, normal_map)

    original = tuple(
        OriginalPart(p.material, p.vertices, p.faces, p.uv, face_tile, i in unwrapped)
        for i, (p, face_tile) in enumerate(zip(parts, part_face_tile, strict=True))
    )
    report = _report(
        source.name, original, mesh, tiles, tile_local_uv, n_degenerate, raster_resolution, problems
    )
    return PreparedMesh(
        mesh,
        original,
        tuple(tiles),
        source_part,
        source_face,
        transform,
        texture,
        source.up_axis,
        float(source.meters_per_unit),
        report,
        int(texture_size),
    )


def _unwrap_parts(name: str, parts: list[SourcePart], time_limit_s: float, problems: list[str]):
    """Unwrap the parts without UVs. An unwrapped part sharing its material with another part
    gets its own material name (it cannot share that material's UV space)."""
    result, unwrapped = [], set()
    for i, part in enumerate(parts):
        if part.uv is not None:
            result.append(part)
            continue
        atlas = unwrap(
            part.vertices,
            part.faces,
            mesh_name=f"{name} part {i} ({part.material})",
            time_limit_s=time_limit_s,
        )
        material = part.material
        if sum(p.material == material for p in parts) > 1:
            material = f"{material}_part{i}"
            problems.append(f"unwrapped part {i} gets its own material {material!r}")
        if part.base_color or part.normal_map:
            problems.append(f"part {i} has textures but no UVs: its textures are ignored")
        result.append(SourcePart(material, part.vertices[atlas.vertex_map], atlas.faces, atlas.uv))
        unwrapped.add(i)
    if unwrapped:
        problems.append(
            f"{len(unwrapped)} part(s) had no UVs and were unwrapped with xatlas; export writes "
            "the unwrapped topology (vertices split along the new UV seams)"
        )
    return result, unwrapped


def _assign_tiles(parts: list[SourcePart]):
    """Tile keys (material, udim) in order of material appearance, the UDIM materials, and the
    (F,) int64 tile index of every face of every part."""
    udim_materials = {p.material for p in parts if _is_udim(p)}
    part_face_udim = [_face_udims(p, p.material in udim_materials) for p in parts]
    materials = list(dict.fromkeys(p.material for p in parts))
    keys = {
        (p.material, int(u)) for p, udims in zip(parts, part_face_udim, strict=True) for u in udims
    }
    tile_keys = sorted(keys, key=lambda key: (materials.index(key[0]), key[1]))
    tile_index = {key: i for i, key in enumerate(tile_keys)}
    part_face_tile = [
        np.array([tile_index[(p.material, int(u))] for u in udims], dtype=np.int64)
        for p, udims in zip(parts, part_face_udim, strict=True)
    ]
    return tile_keys, udim_materials, part_face_tile


def _working_topology(parts, keep, part_face_tile):
    """Split vertices so each lies in one tile: one working vertex per (part, vertex, tile) used
    by a kept face, ordered by part, then vertex (a one-tile mesh keeps its vertex order).

    Returns vertex_global (V_w,) index into the concatenated part vertices, vertex_tile (V_w,),
    and the working faces (F_w, 3)."""
    kept = list(zip(parts, keep, part_face_tile, strict=True))
    corner_key = np.stack(
        [
            np.repeat(np.concatenate([np.full(int(k.sum()), i) for i, k in enumerate(keep)]), 3),
            np.concatenate([p.faces[k] for p, k, _ in kept]).reshape(-1),
            np.repeat(np.concatenate([t[k] for _, k, t in kept]), 3),
        ],
        axis=1,
    )
    keys, inverse = np.unique(corner_key, axis=0, return_inverse=True)
    vertex_global = np.cumsum([0] + [len(p.vertices) for p in parts])[keys[:, 0]] + keys[:, 1]
    return vertex_global, keys[:, 2], inverse.reshape(-1, 3).astype(np.int64)


def _is_udim(part: SourcePart) -> bool:
    """Whether a part's faces are grouped by UDIM tile: a UDIM texture set, or no texture and
    every face inside one unit UV tile with more than one tile used. Either way every face must
    sit in a valid UDIM tile (u in [0, 10), v >= 0); otherwise the part is one REPEAT tile."""
    corners = part.uv[part.faces]
    cell = np.floor(corners.mean(axis=1))
    if (cell[:, 0] < 0).any() or (cell[:, 0] > 9).any() or (cell[:, 1] < 0).any():
        return False
    if part.udim:
        return True
    if part.base_color or part.normal_map:
        return False
    inside = (corners >= cell[:, None] - 1e-6) & (corners <= cell[:, None] + 1 + 1e-6)
    return bool(inside.all()) and len(np.unique(cell, axis=0)) > 1


def _face_udims(part: SourcePart, udim: bool) -> np.ndarray:
    """(F,) int64 UDIM tile of each face (its UV centroid's unit tile); 1001 when not UDIM."""
    if not udim:
        return np.full(len(part.faces), UDIM_FIRST, dtype=np.int64)
    cell = np.floor(part.uv[part.faces].mean(axis=1)).astype(np.int64)
    return UDIM_FIRST + cell[:, 0] + 10 * cell[:, 1]


def _udim_origin(udim: int) -> np.ndarray:
    return np.array([(udim - UDIM_FIRST) % 10, (udim - UDIM_FIRST) // 10], dtype=np.float64)


def _nondegenerate(vertices: np.ndarray, faces: np.ndarray, diagonal: float) -> np.ndarray:
    """(F,) bool: corners distinct and area above a tiny fraction of the squared diagonal."""
    t = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)
    distinct = (
        (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    )
    return distinct & (area > _DEGENERATE_AREA * diagonal**2)


def _up_to_y(up_axis: str) -> np.ndarray:
    """(3, 3) rotation taking the file's up axis to +Y (Z-up: (x, y, z) -> (x, z, -y))."""
    if up_axis == "Y":
        return np.eye(3)
    return np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def _layout_tiles(tile_keys, udim_materials, parts, tile_local_uv, atlas_size: int):
    """Tile table and gutter (texels): identity for one tile, else a square grid of cells, each
    an inner square for the tile plus a gutter wide enough for the largest UV overshoot."""

    def has(material: str, udim: int, name: str) -> bool:
        return any(p.material == material and udim in getattr(p, name) for p in parts)

    def tile(key, offset, scale) -> Tile:
        material, udim = key
        return Tile(
            material,
            udim,
            material in udim_materials,
            offset,
            scale,
            has(material, udim, "base_color"),
            has(material, udim, "normal_map"),
        )

    if len(tile_keys) == 1:
        return [tile(tile_keys[0], (0.0, 0.0), 1.0)], 0
    cols = math.ceil(math.sqrt(len(tile_keys)))
    cell = atlas_size // cols
    overshoot = max(_overshoot(local) for local in tile_local_uv)
    inner = int((cell - 2 * _FILTER_PAD_PX) / (1.0 + 2.0 * min(overshoot, MAX_GUTTER)))
    if inner < 8:
        raise MeshError(
            f"atlas_size {atlas_size} leaves {inner} texels per tile for {len(tile_keys)} tiles: "
            "raise atlas_size"
        )
    gutter = (cell - inner) // 2
    tiles = []
    for i, key in enumerate(tile_keys):
        row, col = divmod(i, cols)
        offset = ((col * cell + gutter) / atlas_size, (row * cell + gutter) / atlas_size)
        tiles.append(tile(key, offset, inner / atlas_size))
    return tiles, gutter


def _overshoot(local_uv: np.ndarray) -> float:
    """How far tile-local uv (n, 2) reaches past [0, 1] (0 when inside)."""
    if len(local_uv) == 0:
        return 0.0
    return float(max(0.0, -local_uv.min(), local_uv.max() - 1.0))


def _composite(tiles, tile_keys, parts, name: str, atlas_size: int, gutter: int):
    """Working-atlas image of the parts' `name` textures, or None when no part has one.

    One tile: its texture, unresampled. Several: each tile's texture resized into its cell and
    wrapped into the gutter (REPEAT); a tile without a texture is black albedo / flat normal."""
    images = {}
    for p in parts:
        for udim, img in getattr(p, name).items():
            images.setdefault((p.material, udim), img)
    if not images:
        return None
    if len(tiles) == 1:
        return images[tile_keys[0]].copy() if tile_keys[0] in images else None
    import cv2

    empty = np.array([0.0, 0.0, 1.0] if name == "normal_map" else [0.0] * 3, dtype=np.float32)
    atlas = np.broadcast_to(empty, (atlas_size, atlas_size, 3)).copy()
    for tile, key in zip(tiles, tile_keys, strict=True):
        inner = round(tile.scale * atlas_size)
        x0, y0 = round(tile.offset[0] * atlas_size), round(tile.offset[1] * atlas_size)
        source = images.get(key)
        if source is None:
            block = np.broadcast_to(empty, (inner, inner, 3))
        else:
            shrink = source.shape[0] > inner or source.shape[1] > inner
            interpolation = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
            block = cv2.resize(source, (inner, inner), interpolation=interpolation)
        block = np.pad(block, ((gutter, gutter), (gutter, gutter), (0, 0)), mode="wrap")
        top = atlas_size - (y0 + inner + gutter)  # image rows run down, v runs up
        atlas[top : top + inner + 2 * gutter, x0 - gutter : x0 + inner + gutter] = block
    return atlas


def uv_texel_counts(uv: np.ndarray, faces: np.ndarray, resolution: int) -> tuple[np.ndarray, int]:
    """How many faces cover each texel centre of a `resolution`^2 raster of [0, 1]^2.

    uv : (V, 2) float, wrapped with REPEAT; faces : (F, 3) int. Returns counts (R, R) int64 (row
    0 at v = 0) and the number of faces left out because their UV box spans more than one unit
    tile. A texel centre exactly on an edge counts for neither face (the edge function is exactly
    antisymmetric), so faces sharing an edge never count as overlapping. Mirrored faces count.
    """
    tri = np.asarray(uv, dtype=np.float64)[np.asarray(faces, dtype=np.int64)] * resolution
    first = np.floor(tri.min(axis=1) - 0.5).astype(np.int64) + 1  # texel centres at i + 0.5
    last = np.ceil(tri.max(axis=1) - 0.5).astype(np.int64) - 1
    size = np.maximum(last - first + 1, 0)
    spanning = (size > resolution).any(axis=1)
    size[spanning] = 0
    n = size[:, 0] * size[:, 1]
    cumulative = np.cumsum(n)
    budget = 1 << 22  # candidate texels per chunk
    bounds = np.searchsorted(cumulative, np.arange(budget, cumulative[-1], budget), side="right")
    counts = np.zeros(resolution * resolution, dtype=np.int64)
    for start, stop in itertools.pairwise([0, *bounds.tolist(), len(n)]):
        n_chunk = n[start:stop]
        if n_chunk.sum() == 0:
            continue
        face = np.repeat(np.arange(start, stop), n_chunk)
        local = np.arange(n_chunk.sum()) - np.repeat(np.cumsum(n_chunk) - n_chunk, n_chunk)
        ix = first[face, 0] + local % size[face, 0]
        iy = first[face, 1] + local // size[face, 0]
        px, py = ix + 0.5, iy + 0.5
        a, b, c = tri[face, 0], tri[face, 1], tri[face, 2]
        e0, e1, e2 = _edge(b, c, px, py), _edge(c, a, px, py), _edge(a, b, px, py)
        inside = ((e0 > 0) & (e1 > 0) & (e2 > 0)) | ((e0 < 0) & (e1 < 0) & (e2 < 0))
        texel = (iy[inside] % resolution) * resolution + ix[inside] % resolution
        counts += np.bincount(texel, minlength=resolution * resolution)
    return counts.reshape(resolution, resolution), int(spanning.sum())


def _edge(a: np.ndarray, b: np.ndarray, px: np.ndarray, py: np.ndarray) -> np.ndarray:
    """Edge function of p against a -> b, exactly antisymmetric in (a, b)."""
    return (a[:, 0] - px) * (b[:, 1] - py) - (a[:, 1] - py) * (b[:, 0] - px)


def count_uv_charts(faces: np.ndarray, n_vertices: int) -> int:
    """Number of UV charts: connected components of faces through shared (UV-split) vertices."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    f = np.asarray(faces, dtype=np.int64)
    rows = np.concatenate([f[:, 0], f[:, 1]])
    cols = np.concatenate([f[:, 1], f[:, 2]])
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n_vertices, n_vertices))
    _, labels = connected_components(graph, directed=False)
    return len(np.unique(labels[f[:, 0]]))


def topology_defects(vertices: np.ndarray, faces: np.ndarray) -> tuple[int, int]:
    """(faces repeating an earlier face's corners, edges shared by more than two faces), with
    vertices at the same position taken as one (UV seams split vertices, not the surface)."""
    _, weld = np.unique(np.asarray(vertices), axis=0, return_inverse=True)
    corners = np.sort(weld.reshape(-1)[np.asarray(faces)], axis=1)
    duplicates = len(corners) - len(np.unique(corners, axis=0))
    edges = np.concatenate([corners[:, [0, 1]], corners[:, [1, 2]], corners[:, [0, 2]]])
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return int(duplicates), int((counts > 2).sum())


def _report(name, original, mesh, tiles, tile_local_uv, n_degenerate, resolution, problems):
    """The JSON-ready report of `prepare_mesh`; adds the UV findings to `problems`."""
    counts, spanning = uv_texel_counts(mesh.uv, mesh.faces, resolution)
    covered = int((counts > 0).sum())
    overlap = float((counts > 1).sum() / covered) if covered else 0.0
    signed = mesh.uv_face_areas
    tiny = 1e-12 * float(np.abs(signed).max(initial=0.0))
    mirrored = int((signed < -tiny).sum())
    zero = int((np.abs(signed) <= tiny).sum())
    out_of_range = int(sum(((loc < 0) | (loc > 1)).any(axis=1).sum() for loc in tile_local_uv))
    all_uv = np.concatenate([p.uv for p in original])
    uv_range = [all_uv.min(axis=0).tolist(), all_uv.max(axis=0).tolist()]
    if out_of_range:
        problems.append(
            f"{out_of_range} working vertices have UVs outside their tile's [0, 1] (uv from "
            f"{np.round(uv_range[0], 4).tolist()} to {np.round(uv_range[1], 4).tolist()}): used as "
            "given, texture lookups wrap (REPEAT)"
        )
        overshoot = max(_overshoot(loc) for loc in tile_local_uv)
        if len(tiles) > 1 and overshoot > MAX_GUTTER:
            problems.append(
                f"tile-local UVs overshoot [0, 1] by up to {overshoot:.3f}, more than the atlas "
                f"gutter absorbs ({MAX_GUTTER}): those texels sample a neighbouring tile"
            )
    if mirrored:
        problems.append(
            f"{mirrored} faces have mirrored UVs (negative UV area): kept; colour textures are "
            "unaffected, normal maps need per-vertex tangent handedness"
        )
    if zero:
        problems.append(f"{zero} faces have zero UV area: they get no texels of their own")
    if overlap > 0:
        problems.append(
            f"{overlap:.2%} of covered texels are covered by more than one face (overlapping UV "
            "charts): kept; such a texel shows one colour on every surface mapped to it"
        )
    if spanning:
        problems.append(f"{spanning} faces span more than one unit UV tile: left out of coverage")
    if len(tiles) > 1:
        problems.append(
            f"{len(tiles)} tiles (material, UDIM tile) composited into one working atlas; export "
            "writes one texture per tile"
        )
    duplicates, non_manifold = topology_defects(mesh.vertices, mesh.faces)
    if duplicates:
        problems.append(
            f"{duplicates} faces repeat another face's three corners: kept and textured alike, "
            "but they z-fight in renders; remove them in the modelling tool"
        )
    if non_manifold:
        problems.append(
            f"{non_manifold} edges are shared by more than two faces (non-manifold): kept; "
            "patches across them may mix surfaces"
        )
    return {
        "source": name,
        "faces": int(sum(len(p.faces) for p in original)),
        "vertices": int(sum(len(p.vertices) for p in original)),
        "working_faces": len(mesh.faces),
        "working_vertices": len(mesh.vertices),
        "degenerate_faces_dropped": n_degenerate,
        "parts": len(original),
        "materials": list(dict.fromkeys(p.material for p in original)),
        "tiles": len(tiles),
        "unwrapped_parts": [i for i, p in enumerate(original) if p.unwrapped],
        "uv_charts": count_uv_charts(mesh.faces, len(mesh.vertices)),
        "uv_coverage": covered / resolution**2,
        "uv_overlap_fraction": overlap,
        "mirrored_faces": mirrored,
        "zero_uv_area_faces": zero,
        "uv_out_of_range_vertices": out_of_range,
        "uv_range": uv_range,
        "faces_spanning_tiles": spanning,
        "duplicate_faces": duplicates,
        "non_manifold_edges": non_manifold,
        "raster_resolution": resolution,
        "problems": problems,
    }
