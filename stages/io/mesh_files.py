"""Mesh files in: OBJ (+MTL), glTF / GLB, PLY and STL through trimesh, USD / USDA / USDC / USDZ
through usd-core (pxr).

`load_mesh_file(path) -> SourceMesh` keeps what the file says: one `SourcePart` per material
group / glTF primitive / USD mesh (or material subset of one), vertices in the file's frame with
scene-graph (glTF) or world (USD) transforms applied, triangle faces, per-vertex UVs split at UV
seams (as trimesh loads with `process=False`, whose vertex order and UV values are kept exactly),
and the base-colour and normal-map textures as float32 images (albedo decoded to linear, normals
to [-1, 1]). `companion_files(path)` lists the files the mesh file references (MTL, textures,
glTF buffers, USD sublayers and assets) so the engine can hash them with it.

Texture files named by a path (OBJ MTL, USD) are read with OpenImageIO (8/16-bit, EXR, UDIM sets
via a `<UDIM>` token in the name); textures embedded in glTF / GLB arrive decoded by trimesh as
PIL images and are converted from those.
"""

from __future__ import annotations

import json
import os
import re
import struct
import tempfile
from pathlib import Path
from urllib.parse import unquote

import numpy as np

from stages.geometry.prepare import UDIM_FIRST, MeshError, SourceMesh, SourcePart
from stages.io.images import read_image, srgb_to_linear

TRIMESH_FORMATS = (".obj", ".gltf", ".glb", ".ply", ".stl")
USD_FORMATS = (".usd", ".usda", ".usdc", ".usdz")
SUPPORTED_FORMATS = TRIMESH_FORMATS + USD_FORMATS
_UDIM_TOKEN = re.compile(r"<udim>", re.IGNORECASE)
# MTL texture-statement options and how many arguments each takes (at most).
_MTL_OPTIONS = {
    "-blendu": 1,
    "-blendv": 1,
    "-bm": 1,
    "-boost": 1,
    "-cc": 1,
    "-clamp": 1,
    "-imfchan": 1,
    "-mm": 2,
    "-o": 3,
    "-s": 3,
    "-t": 3,
    "-texres": 1,
    "-type": 1,
}


def load_mesh_file(path: str | os.PathLike) -> SourceMesh:
    """Load a mesh file into a `SourceMesh` (see the module docstring for what is kept)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in SUPPORTED_FORMATS:
        raise MeshError(
            f"{path}: unsupported mesh format {suffix or '(no extension)'!r}; supported are "
            f"{', '.join(SUPPORTED_FORMATS)}: convert it, e.g. with Blender, to glTF or OBJ"
        )
    if not path.is_file():
        raise FileNotFoundError(
            f"mesh file {path} does not exist: check the mesh path (relative paths are taken "
            "from the folder the pipeline runs in)"
        )
    return _load_usd(path) if suffix in USD_FORMATS else _load_trimesh(path)


def companion_files(path: str | os.PathLike) -> list[Path]:
    """The existing files `path` references (MTL files and textures of an OBJ, external buffers
    and images of a glTF, textures of a PLY, sublayers / references / textures of a USD), sorted,
    without `path` itself."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".obj":
        found = []
        for mtl in _mtl_files(path):
            found.append(mtl)
            found += [f for statement in _parse_mtl(mtl).values() for f in statement.values()]
        files = [tile for f in found for tile in _expand_udim(f)]
    elif suffix in (".gltf", ".glb"):
        files = [path.parent / uri for uri in _gltf_uris(path)]
    elif suffix == ".ply":
        files = [path.parent / name for name in _ply_texture_names(path)]
    elif suffix in USD_FORMATS:
        files = _usd_dependencies(path)
    else:
        files = []
    unique = {f.resolve() for f in files if f.is_file()}
    unique.discard(path.resolve())
    return sorted(unique)


# --- trimesh formats -----------------------------------------------------------------------


def _load_trimesh(path: Path) -> SourceMesh:
    import trimesh

    if path.suffix.lower() == ".obj":
        with path.open("rb") as f:
            head = f.read(65536)
        if b"\0" in head:  # OBJ is text; trimesh would read binary data as an empty mesh
            raise MeshError(f"{path}: not an OBJ file: it holds binary data, and OBJ is text "
                            "('v x y z' and 'f a b c' lines); check the file and its extension")
    try:
        scene = trimesh.load_scene(str(path), process=False)
    except Exception as error:  # trimesh raises many kinds; all mean "cannot parse this file"
        raise MeshError(
            f"{path}: cannot read it as {path.suffix.lower()}: {error}; check that the file is "
            "complete and really in that format"
        ) from error
    mtl = {}
    if path.suffix.lower() == ".obj":
        for mtl_file in _mtl_files(path):
            mtl.update(_parse_mtl(mtl_file))
    parts, notes = [], []
    for node in scene.graph.nodes_geometry:
        transform, geometry_name = scene.graph[node]
        geometry = scene.geometry[geometry_name]
        if isinstance(geometry, trimesh.PointCloud):  # kept, so the checks can name it
            parts.append(SourcePart(str(geometry_name), geometry.vertices, np.zeros((0, 3))))
            continue
        if not isinstance(geometry, trimesh.Trimesh):
            notes.append(f"{geometry_name}: not a surface ({type(geometry).__name__}), skipped")
            continue
        vertices, faces = _transformed(geometry.vertices, geometry.faces, np.asarray(transform))
        visual = geometry.visual
        material = getattr(visual, "material", None)
        name = getattr(material, "name", None) or str(geometry_name)
        uv = getattr(visual, "uv", None)
        if uv is not None and len(uv) != len(vertices):
            notes.append(f"{name}: {len(uv)} UVs for {len(vertices)} vertices, UVs ignored")
            uv = None
        if name in mtl:
            base_color, normal_map, udim = _mtl_textures(mtl[name], notes)
        else:
            base_color, normal_map, udim = _pil_textures(material), _pil_normals(material), False
        parts.append(SourcePart(name, vertices, faces, uv, base_color, normal_map, udim))
    return SourceMesh(str(path), tuple(parts), notes=tuple(notes))


def _transformed(vertices, faces, transform: np.ndarray):
    """Apply a (4, 4) column-vector transform; a mirroring one flips the winding back to CCW."""
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if np.array_equal(transform, np.eye(4)):
        return vertices, faces
    vertices = vertices @ transform[:3, :3].T + transform[:3, 3]
    if np.linalg.det(transform[:3, :3]) < 0:
        faces = faces[:, ::-1]
    return vertices, faces


def _pil_textures(material) -> dict[int, np.ndarray]:
    """Base colour of a trimesh material (PIL image, sRGB) as linear float32, times the base
    colour factor; empty when there is no texture."""
    image = getattr(material, "baseColorTexture", None) or getattr(material, "image", None)
    if image is None:
        return {}
    rgb = srgb_to_linear(np.asarray(image.convert("RGB"), dtype=np.float64) / 255.0)
    factor = getattr(material, "baseColorFactor", None)
    if factor is not None:
        rgb = rgb * (np.asarray(factor, dtype=np.float64)[:3] / 255.0)
    return {UDIM_FIRST: rgb.astype(np.float32)}


def _pil_normals(material) -> dict[int, np.ndarray]:
    """Tangent-space normal map of a trimesh PBR material, decoded to [-1, 1]."""
    image = getattr(material, "normalTexture", None)
    if image is None:
        return {}
    rgb = np.asarray(image.convert("RGB"), dtype=np.float64) / 255.0
    return {UDIM_FIRST: (2.0 * rgb - 1.0).astype(np.float32)}


def _mtl_files(obj: Path) -> list[Path]:
    """MTL files named by the `mtllib` statements of an OBJ."""
    files = []
    with open(obj, encoding="utf-8", errors="replace") as lines:
        for line in lines:
            if line.startswith("mtllib"):
                files += [obj.parent / name for name in line.split()[1:]]
    return files


def _parse_mtl(mtl: Path) -> dict[str, dict[str, Path]]:
    """material -> {texture statement (map_Kd, norm, map_Bump, ...): file} of an MTL file."""
    materials: dict[str, dict[str, Path]] = {}
    if not mtl.is_file():
        return materials
    current = None
    with open(mtl, encoding="utf-8", errors="replace") as lines:
        for line in lines:
            tokens = line.split()
            if not tokens or tokens[0].startswith("#"):
                continue
            key = tokens[0]
            if key == "newmtl":
                current = materials.setdefault(" ".join(tokens[1:]), {})
            elif current is not None and (key.lower().startswith("map_") or key in _MAP_KEYS):
                name = _mtl_file_name(tokens[1:])
                if name:
                    current[key] = mtl.parent / name.replace("\\", "/")
    return materials


_MAP_KEYS = ("bump", "norm", "disp", "decal", "refl")


def _mtl_file_name(tokens: list[str]) -> str:
    """The file name of an MTL texture statement, its options (`-s 1 1 1`, `-bm 0.5`) skipped."""
    i = 0
    while i < len(tokens) and tokens[i] in _MTL_OPTIONS:
        n = _MTL_OPTIONS[tokens[i]]
        i += 1
        taken = 0
        while taken < n and i < len(tokens) - 1 and _is_number_or_flag(tokens[i]):
            i += 1
            taken += 1
    return " ".join(tokens[i:])


def _is_number_or_flag(token: str) -> bool:
    if token in ("on", "off", "r", "g", "b", "m", "l", "z", "sphere", "cube_top"):
        return True
    try:
        float(token)
    except ValueError:
        return False
    return True


def _expand_udim(path: Path) -> list[Path]:
    """The tile files of a `<UDIM>` path (sorted), or [path]."""
    if not _UDIM_TOKEN.search(path.name):
        return [path]
    pattern = re.compile(
        "^" + re.escape(_UDIM_TOKEN.sub("\0", path.name)).replace("\0", r"(1\d\d\d)") + "$"
    )
    if not path.parent.is_dir():
        return []
    return sorted(p for p in path.parent.iterdir() if pattern.match(p.name))


def _udim_of(path: Path, template: Path) -> int:
    pattern = re.escape(_UDIM_TOKEN.sub("\0", template.name)).replace("\0", r"(1\d\d\d)")
    return int(re.match(pattern, path.name).group(1))


def _mtl_textures(statements: dict[str, Path], notes: list[str]):
    """(base colour tiles, normal-map tiles, is UDIM) of one MTL material."""
    colour = statements.get("map_Kd")
    normal = statements.get("norm") or statements.get("map_Bump") or statements.get("bump")
    udim = any(_UDIM_TOKEN.search(p.name) for p in (colour, normal) if p is not None)
    return (
        _read_tiles(colour, notes, srgb=True, normal=False),
        _read_tiles(normal, notes, srgb=False, normal=True),
        udim,
    )


def _read_tiles(template: Path | None, notes, *, srgb: bool, normal: bool):
    """UDIM tile -> image for a texture path (a plain path is tile 1001); missing files are
    noted, not fatal (the texture is optional ground truth)."""
    if template is None:
        return {}
    files = _expand_udim(template)
    if not files or not files[0].is_file():
        notes.append(f"texture {template} not found: the mesh is loaded without it")
        return {}
    tiles = {}
    for file in files:
        image = read_image(file, srgb=srgb)
        tile = _udim_of(file, template) if _UDIM_TOKEN.search(template.name) else UDIM_FIRST
        image = _rgb(image)
        if normal:
            if _is_grey(image):
                notes.append(f"{file.name} is a grey bump (height) map, not a normal map: ignored")
                return {}
            image = 2.0 * image - 1.0
        tiles[tile] = image.astype(np.float32)
    return tiles


def _is_grey(image: np.ndarray) -> bool:
    """True when all three channels of (H, W, 3) are equal (a height map stored as RGB)."""
    return bool(
        np.array_equal(image[..., 0], image[..., 1])
        and np.array_equal(image[..., 1], image[..., 2])
    )


def _rgb(image: np.ndarray) -> np.ndarray:
    """(H, W, C) -> (H, W, 3): grey is repeated, alpha dropped."""
    if image.shape[2] in (1, 2):
        return np.repeat(image[..., :1], 3, axis=2)
    return image[..., :3]


def _gltf_uris(path: Path) -> list[str]:
    """External (non-data) buffer and image URIs of a .gltf or .glb, percent-decoded."""
    data = path.read_bytes()
    if path.suffix.lower() == ".glb":
        if len(data) < 20 or data[:4] != b"glTF":
            return []
        (length,) = struct.unpack_from("<I", data, 12)
        document = json.loads(data[20 : 20 + length])
    else:
        document = json.loads(data)
    uris = [item.get("uri") for key in ("buffers", "images") for item in document.get(key, [])]
    return [unquote(u) for u in uris if u and not u.startswith("data:")]


def _ply_texture_names(path: Path) -> list[str]:
    """`comment TextureFile <name>` entries of a PLY header."""
    names = []
    with open(path, "rb") as ply:
        for raw in ply:
            line = raw.decode("latin-1").strip()
            if line.lower().startswith("comment texturefile"):
                names.append(line.split(None, 2)[2])
            if line == "end_header":
                break
    return names


# --- USD -----------------------------------------------------------------------------------


def _load_usd(path: Path) -> SourceMesh:
    from pxr import Tf, Usd, UsdGeom

    try:
        stage = Usd.Stage.Open(str(path))
    except Tf.ErrorException as error:
        raise MeshError(
            f"{path}: usd-core cannot open it as a USD stage ({str(error).strip()}); check that "
            "the file is complete and valid"
        ) from error
    xforms = UsdGeom.XformCache(Usd.TimeCode.Default())
    parts, notes = [], []
    for prim in Usd.PrimRange.Stage(stage, Usd.TraverseInstanceProxies()):
        if not prim.IsA(UsdGeom.Mesh):
            continue
        imageable = UsdGeom.Imageable(prim)
        if imageable.ComputeVisibility() == UsdGeom.Tokens.invisible:
            notes.append(f"{prim.GetPath()}: invisible, skipped")
            continue
        world = np.asarray(xforms.GetLocalToWorldTransform(prim), dtype=np.float64).T
        parts += _usd_mesh_parts(UsdGeom.Mesh(prim), world, notes)
    return SourceMesh(
        str(path),
        tuple(parts),
        up_axis=str(UsdGeom.GetStageUpAxis(stage)),
        meters_per_unit=float(UsdGeom.GetStageMetersPerUnit(stage)),
        notes=tuple(notes),
    )


def _usd_mesh_parts(mesh, world: np.ndarray, notes: list[str]) -> list[SourcePart]:
    """One part per material subset of a UsdGeom.Mesh (or one for the whole mesh)."""
    from pxr import UsdGeom, UsdShade

    prim = mesh.GetPrim()
    points = np.asarray(mesh.GetPointsAttr().Get() or [], dtype=np.float64).reshape(-1, 3)
    counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get() or [], dtype=np.int64)
    corners = np.asarray(mesh.GetFaceVertexIndicesAttr().Get() or [], dtype=np.int64)
    if counts.sum() != len(corners):
        notes.append(f"{prim.GetPath()}: face counts and indices disagree, skipped")
        return []
    corner_uv = _usd_corner_uv(prim, counts, corners, len(points), notes)
    left_handed = mesh.GetOrientationAttr().Get() == UsdGeom.Tokens.leftHanded
    flip = left_handed != (np.linalg.det(world[:3, :3]) < 0)
    points = points @ world[:3, :3].T + world[:3, 3]

    binding = UsdShade.MaterialBindingAPI(prim)
    groups = []  # (material prim or None, polygon indices)
    in_subset = np.zeros(len(counts), dtype=bool)
    for subset in binding.GetMaterialBindSubsets():
        polygons = np.asarray(subset.GetIndicesAttr().Get() or [], dtype=np.int64)
        polygons = polygons[(polygons >= 0) & (polygons < len(counts))]
        in_subset[polygons] = True
        material = UsdShade.MaterialBindingAPI(subset.GetPrim()).ComputeBoundMaterial()[0]
        groups.append((material, polygons))
    rest = np.flatnonzero(~in_subset)
    if len(rest):
        groups.insert(0, (binding.ComputeBoundMaterial()[0], rest))
    parts = []
    for material, polygons in groups:
        tri_corners = _triangulate(points, corners, counts, polygons)  # (T, 3) corners
        if flip:
            tri_corners = tri_corners[:, ::-1]
        name = material.GetPrim().GetName() if material else prim.GetName()
        vertices, faces, uv = _split_corners(points, corners, corner_uv, tri_corners)
        base_color, normal_map, udim = _usd_textures(material, notes)
        parts.append(SourcePart(name, vertices, faces, uv, base_color, normal_map, udim))
    return parts


def _usd_corner_uv(prim, counts, corners, n_points: int, notes) -> np.ndarray | None:
    """(n_corners, 2) float64 uv per face corner from the `st` primvar (or the first texture-
    coordinate primvar), flipped to nothing: USD st has v = 0 at the bottom, like OBJ."""
    from pxr import Sdf, UsdGeom

    primvars = UsdGeom.PrimvarsAPI(prim)
    primvar = primvars.GetPrimvar("st")
    if not primvar or not primvar.HasValue():
        candidates = [
            p
            for p in primvars.GetPrimvarsWithValues()
            if p.GetTypeName().role == Sdf.ValueTypeNames.TexCoord2f.role
        ]
        if not candidates:
            return None
        primvar = candidates[0]
    values = np.asarray(primvar.ComputeFlattened(), dtype=np.float64).reshape(-1, 2)
    interpolation = primvar.GetInterpolation()
    if interpolation == UsdGeom.Tokens.faceVarying and len(values) == len(corners):
        return values
    if interpolation in (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying) and len(values) == n_points:
        return values[corners]
    if interpolation == UsdGeom.Tokens.uniform and len(values) == len(counts):
        return np.repeat(values, counts, axis=0)
    notes.append(
        f"{prim.GetPath()}: primvar {primvar.GetPrimvarName()} has {len(values)} values with "
        f"{interpolation} interpolation, which does not fit the mesh: UVs ignored"
    )
    return None


def _triangulate(points: np.ndarray, corners: np.ndarray, counts: np.ndarray,
                 polygons: np.ndarray) -> np.ndarray:
    """(T, 3) corner indices triangulating the chosen polygons, n - 2 triangles each in polygon
    order, with the polygon's winding. Convex polygons are fans (corner 0, i, i + 1); a concave
    quad is split along the diagonal from its reflex corner; other concave polygons are ear-
    clipped (mapbox_earcut) in their best-fit plane. A polygon earcut cannot split (it crosses
    itself) stays a fan."""
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])[polygons]
    sizes = counts[polygons]
    n_tri = np.maximum(sizes - 2, 0)
    first = np.repeat(starts, n_tri)
    step = np.arange(n_tri.sum()) - np.repeat(np.cumsum(n_tri) - n_tri, n_tri)
    triangles = np.stack([first, first + step + 1, first + step + 2], axis=1)

    # Reflex corners, per corner of every polygon of 4 or more, against the polygon's Newell
    # normal (its orientation follows the winding).
    many = np.flatnonzero(sizes >= 4)
    if len(many) == 0:
        return triangles
    size = sizes[many]
    offsets = np.cumsum(size) - size  # each polygon's first entry in the per-corner arrays
    local = np.arange(size.sum()) - np.repeat(offsets, size)
    base = np.repeat(starts[many], size)
    ring = np.repeat(size, size)
    at = points[corners[base + local]]
    after = points[corners[base + (local + 1) % ring]]
    before = points[corners[base + (local - 1) % ring]]
    normal = np.add.reduceat(np.cross(at, after), offsets)
    turn = np.einsum("ij,ij->i", np.cross(at - before, after - at), np.repeat(normal, size, 0))
    reflex = turn < -1e-12 * np.repeat(np.einsum("ij,ij->i", normal, normal), size)
    concave = np.add.reduceat(reflex, offsets) > 0
    rows = np.cumsum(n_tri) - n_tri  # each polygon's first triangle
    for j in np.flatnonzero(concave):
        i, n, start = many[j], size[j], starts[many[j]]
        flags = reflex[offsets[j]:offsets[j] + n]
        if n == 4:
            if flags[1] or flags[3]:  # the diagonal 0-2 lies outside: split along 1-3
                triangles[rows[i]:rows[i] + 2] = start + np.array([[1, 2, 3], [1, 3, 0]])
            continue
        ears = _ear_clip(points[corners[start:start + n]], normal[j])
        if ears is not None:
            triangles[rows[i]:rows[i] + n - 2] = start + ears
    return triangles


def _ear_clip(ring: np.ndarray, normal: np.ndarray) -> np.ndarray | None:
    """(n - 2, 3) local corner indices ear-clipping one polygon (n, 3) in the plane of its
    normal, with its winding, or None where earcut cannot (a polygon that crosses itself)."""
    import mapbox_earcut

    length = np.linalg.norm(normal)
    if length == 0:
        return None
    w = normal / length
    u = np.cross(w, [1.0, 0.0, 0.0] if abs(w[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(w, u)
    flat = np.column_stack([ring @ u, ring @ v])
    ears = mapbox_earcut.triangulate_float64(flat, np.array([len(ring)], dtype=np.uint32))
    ears = ears.reshape(-1, 3).astype(np.int64)
    if len(ears) != len(ring) - 2:
        return None
    a, b, c = flat[ears[:, 0]], flat[ears[:, 1]], flat[ears[:, 2]]
    cross = (b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0]
    return np.where((cross < 0)[:, None], ears[:, ::-1], ears)


def _split_corners(points, corners, corner_uv, tri_corners):
    """Vertices split where a point has several UVs: one vertex per (point, uv) in use, ordered
    by point index, then uv."""
    used = tri_corners.reshape(-1)
    point = corners[used]
    if corner_uv is None:
        keys = point[:, None].astype(np.float64)
    else:
        keys = np.column_stack([point.astype(np.float64), corner_uv[used]])
    unique, inverse = np.unique(keys, axis=0, return_inverse=True)
    vertices = points[unique[:, 0].astype(np.int64)]
    uv = None if corner_uv is None else unique[:, 1:3]
    return vertices, inverse.reshape(-1, 3).astype(np.int64), uv


def _usd_textures(material, notes):
    """(base colour tiles, normal-map tiles, is UDIM) of a UsdPreviewSurface material."""
    if not material:
        return {}, {}, False
    surface = material.ComputeSurfaceSource()[0]
    if not surface:
        return {}, {}, False
    colour = _usd_texture_input(surface, "diffuseColor")
    normal = _usd_texture_input(surface, "normal")
    base_color = _usd_read_tiles(colour, notes, normal=False)
    normal_map = _usd_read_tiles(normal, notes, normal=True)
    udim = any(t is not None and _UDIM_TOKEN.search(t[0].path) for t in (colour, normal))
    return base_color, normal_map, udim


def _usd_texture_input(surface, name: str):
    """(asset path, source colour space, file attribute) of the UsdUVTexture feeding a surface
    input, or None."""
    surface_input = surface.GetInput(name)
    if not surface_input:
        return None
    sources = surface_input.GetConnectedSources()[0]
    if not sources:
        return None
    from pxr import UsdShade

    texture = UsdShade.Shader(sources[0].source.GetPrim())
    file_input = texture.GetInput("file")
    if not file_input or file_input.Get() is None:
        return None
    colour_space = texture.GetInput("sourceColorSpace")
    space = str(colour_space.Get()) if colour_space and colour_space.Get() else "auto"
    return file_input.Get(), space, file_input.GetAttr()


def _usd_read_tiles(texture, notes, *, normal: bool):
    """UDIM tile -> image of a USD texture reference (packaged USDZ assets included)."""
    if texture is None:
        return {}
    asset, space, attribute = texture
    srgb = not normal and space != "raw"
    if _UDIM_TOKEN.search(asset.path):
        layer = attribute.GetPropertyStack()[0].layer
        from pxr import Sdf

        template = Path(Sdf.ComputeAssetPathRelativeToLayer(layer, asset.path))
        tiles = {
            _udim_of(f, template): _rgb(read_image(f, srgb=srgb)) for f in _expand_udim(template)
        }
    elif asset.resolvedPath:
        tiles = {UDIM_FIRST: _rgb(_read_usd_asset(asset.resolvedPath, srgb=srgb))}
    else:
        notes.append(f"texture {asset.path} not found: the mesh is loaded without it")
        return {}
    if normal:
        tiles = {k: 2.0 * v - 1.0 for k, v in tiles.items()}
    return {k: v.astype(np.float32) for k, v in tiles.items()}


def _read_usd_asset(resolved: str, *, srgb: bool) -> np.ndarray:
    """Read an image that USD resolved; one inside a package (`a.usdz[tex.png]`) is copied out
    through the asset resolver into a temporary file first."""
    if "[" not in resolved:
        return read_image(resolved, srgb=srgb)
    from pxr import Ar

    asset = Ar.GetResolver().OpenAsset(Ar.ResolvedPath(resolved))
    if asset is None:
        raise MeshError(f"cannot open packaged texture {resolved}: is the USDZ complete?")
    suffix = Path(resolved.rstrip("]").split("[")[-1]).suffix
    with tempfile.TemporaryDirectory() as folder:
        copy = Path(folder) / f"texture{suffix}"
        copy.write_bytes(bytes(asset.GetBuffer()))
        return read_image(copy, srgb=srgb)


def _usd_dependencies(path: Path) -> list[Path]:
    """Layers and assets a USD file pulls in (the file itself is dropped by the caller)."""
    from pxr import UsdUtils

    layers, assets, _unresolved = UsdUtils.ComputeAllDependencies(str(path))
    files = [Path(layer.realPath) for layer in layers if layer.realPath]
    return files + [Path(a) for a in assets if "[" not in a]
