"""Export: the user's original topology, scale and placement with a texture.

`export_mesh(prepared, albedo, folder, name)` writes the original parts of a `PreparedMesh` (their
vertices, faces and UVs exactly as loaded, in the user's frame) with textures taken from a
working-atlas image, as any of:
- glTF 2.0 binary `.glb`: metallic-roughness material with an embedded baseColorTexture (and
  metallicRoughnessTexture when given), REPEAT sampler. glTF is Y-up and in metres, so the node
  rotates a Z-up source and scales by its metres-per-unit; positions are float32 relative to the
  mesh centre, which goes in the node's (double) translation.
- USD `.usdc` and `.usdz`: UsdGeom.Mesh + UsdPreviewSurface + UsdUVTexture reading `st`, the
  source's up axis and metres-per-unit, the centre in a double-precision translate op.
- OBJ + MTL, numbers written exactly (shortest round-trip repr).
Textures are written next to the mesh as 8- or 16-bit PNG (sRGB) or EXR (linear), optionally
also as mipmapped `.tx`. Each tile of the working atlas (one per material, or per material and
UDIM tile) gets its own material and texture `<name>_<material>.png` or
`<name>_<material>.<udim>.png` (`<name>.png` where the material has the asset's name); the
UVs stay the user's, which sample the right tile texture because every sampler wraps (REPEAT).

Vertex normals are written smooth (area-weighted, shared across UV seams); normals authored in
the source file are not carried through. OBJ and USD share positions between seam copies again
(exactly equal positions are welded), glTF keeps vertices split as it must. All outputs except
`.tx` are byte-reproducible (the usdz is zipped here with fixed timestamps).
"""

from __future__ import annotations

import json
import os
import re
import struct
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from stages.geometry.mesh import Mesh
from stages.geometry.prepare import OriginalPart, PreparedMesh, Tile
from stages.io.atomic import atomic_path
from stages.io.images import write_exr, write_png, write_tx

FORMATS = ("glb", "usdc", "usdz", "obj")
TEXTURE_FORMATS = {"png8": ".png", "png16": ".png", "exr": ".exr"}
_GL_FLOAT, _GL_UINT = 5126, 5125
_GL_ARRAY_BUFFER, _GL_ELEMENT_ARRAY_BUFFER = 34962, 34963
_GL_REPEAT, _GL_LINEAR, _GL_LINEAR_MIPMAP_LINEAR = 10497, 9729, 9987
_ZIP_TIME = (1980, 1, 1, 0, 0, 0)  # fixed zip timestamps, for reproducible bytes
_USDZ_PADDING_ID = 0x1986  # the zip extra-field id usd-core uses to align usdz members


def export_mesh(
    prepared: PreparedMesh,
    albedo: np.ndarray,
    folder: str | os.PathLike,
    name: str,
    *,
    formats: tuple[str, ...] = FORMATS,
    texture_format: str = "png8",
    metallic_roughness: np.ndarray | None = None,
    tx: bool = False,
) -> list[Path]:
    """Write the textured original mesh; returns the written files, sorted.

    albedo             : (H, W, 3) float32 linear, [0, 1], in the working atlas (its UVs)
    folder, name       : output folder (must exist) and base file name
    formats            : any of "glb", "usdc", "usdz", "obj"
    texture_format     : "png8" | "png16" | "exr" for the texture files next to the mesh (the glb
                         and usdz embed PNG: 16-bit for "png16", else 8-bit)
    metallic_roughness : optional (H, W, 3) float32 in glTF packing (G roughness, B metallic),
                         linear data, same atlas
    tx                 : also write each texture as a mipmapped `.tx`
    """
    folder = Path(folder)
    unknown = set(formats) - set(FORMATS)
    if unknown:
        raise ValueError(f"unknown export formats {sorted(unknown)}: choose from {FORMATS}")
    if texture_format not in TEXTURE_FORMATS:
        raise ValueError(
            f"texture_format must be one of {sorted(TEXTURE_FORMATS)}, got {texture_format!r}"
        )
    channels = {"albedo": _check_texture(albedo, "albedo")}
    if metallic_roughness is not None:
        channels["metallic_roughness"] = _check_texture(metallic_roughness, "metallic_roughness")
    materials = _material_names(prepared.tiles)
    images = {key: tile_images(img, prepared.tiles) for key, img in channels.items()}

    # 1. Texture files next to the mesh (OBJ and USDC reference them).
    textures, written = _write_textures(folder, name, prepared.tiles, images, texture_format, tx)
    # 2. The meshes; glb and usdz embed PNG copies of the textures.
    bits = 16 if texture_format == "png16" else 8
    pngs = {}
    if "glb" in formats or "usdz" in formats:
        pngs = {
            key: [_png_bytes(img, bits, srgb=key == "albedo") for img in per_tile]
            for key, per_tile in images.items()
        }
    if "obj" in formats:
        written += _write_obj(folder, name, prepared, materials, textures)
    if "glb" in formats:
        with atomic_path(folder / f"{name}.glb") as tmp:
            tmp.write_bytes(_glb_bytes(prepared, materials, pngs))
        written.append(folder / f"{name}.glb")
    if "usdc" in formats:
        with atomic_path(folder / f"{name}.usdc") as tmp:
            stage = _usd_stage(prepared, name, materials, textures)  # keeps the layer alive
            stage.GetRootLayer().Export(str(tmp))
        written.append(folder / f"{name}.usdc")
    if "usdz" in formats:
        with atomic_path(folder / f"{name}.usdz") as tmp:
            _write_usdz(tmp, name, prepared, materials, pngs)
        written.append(folder / f"{name}.usdz")
    return sorted(written)


def tile_images(atlas: np.ndarray, tiles: tuple[Tile, ...]) -> list[np.ndarray]:
    """Per-tile textures cut from a working-atlas image (H, W, C): the atlas itself for one
    tile, else each tile's cell resampled (bilinear; exact copies where texels line up) at the
    resolution the atlas gives it."""
    if len(tiles) == 1:
        return [atlas]
    h, w = atlas.shape[:2]
    images = []
    for tile in tiles:
        n = max(1, round(tile.scale * w))
        local = (np.arange(n) + 0.5) / n
        x = _snap((tile.offset[0] + tile.scale * local) * w - 0.5)
        y = _snap((1.0 - (tile.offset[1] + tile.scale * local[::-1])) * h - 0.5)
        images.append(_bilinear(atlas, x, y))
    return images


def usd_validation_errors(path: str | os.PathLike) -> list[str]:
    """Errors (not warnings) from all of usd-core's registered validators on a USD file."""
    from pxr import Tf, Usd, UsdValidation

    try:
        stage = Usd.Stage.Open(str(path))
    except Tf.ErrorException as error:
        return [f"cannot open {path} as a USD stage: {str(error).strip()}"]
    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    found = UsdValidation.ValidationContext(validators).Validate(stage)
    return [
        error.GetErrorAsString()
        for error in found
        if error.GetType() == UsdValidation.ValidationErrorType.Error
    ]


# --- textures ------------------------------------------------------------------------------


def _check_texture(img: np.ndarray, what: str) -> np.ndarray:
    img = np.asarray(img, dtype=np.float32)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"{what} must be (H, W, 3) in the working atlas, got {img.shape}")
    if not np.isfinite(img).all():
        raise ValueError(f"{what} has NaN or infinite texels: fix the stage that made it")
    return img


def _snap(coordinate: np.ndarray) -> np.ndarray:
    """Texel coordinates within 1e-6 of an integer become that integer (exact copies)."""
    nearest = np.round(coordinate)
    return np.where(np.abs(coordinate - nearest) < 1e-6, nearest, coordinate)


def _bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """img sampled at the grid x (n,) columns by y (m,) rows (pixel-centre coordinates),
    clamped to the image -> (m, n, C)."""
    h, w = img.shape[:2]
    x = np.clip(x, 0, w - 1)
    y = np.clip(y, 0, h - 1)
    x0 = np.minimum(np.floor(x).astype(np.int64), w - 2 if w > 1 else 0)
    y0 = np.minimum(np.floor(y).astype(np.int64), h - 2 if h > 1 else 0)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx = (x - x0)[None, :, None].astype(np.float32)
    fy = (y - y0)[:, None, None].astype(np.float32)
    top = img[y0][:, x0] * (1 - fx) + img[y0][:, x1] * fx
    bottom = img[y1][:, x0] * (1 - fx) + img[y1][:, x1] * fx
    return top * (1 - fy) + bottom * fy


def _material_names(tiles: tuple[Tile, ...]) -> list[str]:
    """A unique identifier-safe material name per tile (UDIM tiles get `_<udim>`)."""
    names: list[str] = []
    for tile in tiles:
        base = re.sub(r"[^A-Za-z0-9_]+", "_", tile.material).strip("_") or "material"
        if base[0].isdigit():
            base = f"m_{base}"
        candidate = f"{base}_{tile.udim}" if tile.udim_set else base
        while candidate in names:
            candidate += "_"
        names.append(candidate)
    return names


def _texture_stem(name: str, tile: Tile, key: str) -> str:
    """`<name>_<material>[_mr][.<udim>]`, `<name>` alone for a material of the asset's own name
    (UDIM tiles of one material share the stem)."""
    base = re.sub(r"[^A-Za-z0-9_-]+", "_", tile.material).strip("_") or "material"
    stem = (name if base == name else f"{name}_{base}") + (
        "_mr" if key == "metallic_roughness" else "")
    return f"{stem}.{tile.udim}" if tile.udim_set else stem


def _texture_names(name: str, tiles, channels, suffix: str) -> dict[str, list[str]]:
    """{channel: [texture file name per tile]}, unique even where material names collide."""
    names: dict[str, list[str]] = {}
    for key in channels:
        names[key] = []
        for i, tile in enumerate(tiles):
            stem = _texture_stem(name, tile, key)
            if f"{stem}{suffix}" in names[key]:
                stem = f"{stem}_{i}"
            names[key].append(f"{stem}{suffix}")
    return names


def _write_textures(folder: Path, name: str, tiles, images, texture_format: str, tx: bool):
    """Write a texture file per (channel, tile); returns ({channel: [file name per tile]},
    every path written)."""
    names = _texture_names(name, tiles, images, TEXTURE_FORMATS[texture_format])
    written: list[Path] = []
    for key, per_tile in images.items():
        for file, img in zip(names[key], per_tile, strict=True):
            path = folder / file
            if texture_format == "exr":
                write_exr(path, img)
            else:
                bits = 16 if texture_format == "png16" else 8
                write_png(path, img, bits=bits, srgb=key == "albedo")
            written.append(path)
            if tx:
                write_tx(path.with_suffix(".tx"), img)
                written.append(path.with_suffix(".tx"))
    return names, written


def _png_bytes(img: np.ndarray, bits: int, srgb: bool) -> bytes:
    """PNG file contents for embedding (glb, usdz)."""
    with tempfile.TemporaryDirectory() as scratch:
        path = Path(scratch) / "texture.png"
        write_png(path, img, bits=bits, srgb=srgb)
        return path.read_bytes()


# --- geometry helpers ----------------------------------------------------------------------


def _normals(part: OriginalPart) -> np.ndarray:
    """(V, 3) float64 smooth unit normals of a part (shared across seams); (0, 1, 0) where a
    vertex has no area around it."""
    normals = Mesh(part.vertices, part.faces, part.uv).vertex_normals
    normals[np.linalg.norm(normals, axis=1) == 0] = (0.0, 1.0, 0.0)
    return normals


def _weld(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions with exact duplicates merged, in first-appearance order, and the (V,) index of
    each vertex into them."""
    _, first, inverse = np.unique(vertices, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return vertices[first[order]], rank[inverse.reshape(-1)]


def _centre(prepared: PreparedMesh) -> np.ndarray:
    """Bounding-box centre of all original vertices (kept in float64 outside the float32
    vertex data of glTF and USD)."""
    vertices = np.concatenate([p.vertices for p in prepared.parts])
    return (vertices.min(axis=0) + vertices.max(axis=0)) / 2


# --- OBJ -----------------------------------------------------------------------------------


def _write_obj(folder, name, prepared, materials, textures) -> list[Path]:
    """OBJ with shared positions, per-vertex vt and vn, one usemtl group per tile; and its MTL."""
    vertices = np.concatenate([p.vertices for p in prepared.parts])
    uv = np.concatenate([p.uv for p in prepared.parts])
    normals = np.concatenate([_normals(p) for p in prepared.parts])
    positions, weld = _weld(vertices)
    offsets = np.cumsum([0] + [len(p.vertices) for p in prepared.parts])
    lines = ["# gloss-pipeline export", f"mtllib {name}.mtl"]
    lines += [f"v {x!r} {y!r} {z!r}" for x, y, z in positions.tolist()]
    lines += [f"vt {u!r} {v!r}" for u, v in uv.tolist()]
    lines += [f"vn {x!r} {y!r} {z!r}" for x, y, z in normals.tolist()]
    for t, material in enumerate(materials):
        lines.append(f"usemtl {material}")
        for part, offset in zip(prepared.parts, offsets, strict=False):
            corners = part.faces[part.face_tile == t] + offset
            for a, b, c in corners.tolist():
                lines.append(
                    f"f {weld[a] + 1}/{a + 1}/{a + 1} {weld[b] + 1}/{b + 1}/{b + 1} "
                    f"{weld[c] + 1}/{c + 1}/{c + 1}"
                )
    mtl = ["# gloss-pipeline export"]
    for t, material in enumerate(materials):
        mtl += [f"newmtl {material}", "Ka 0 0 0", "Kd 1 1 1", "Ks 0 0 0", "d 1", "illum 1"]
        mtl.append(f"map_Kd {textures['albedo'][t]}")
        if "metallic_roughness" in textures:
            mr = textures["metallic_roughness"][t]
            mtl += [f"map_Pr -imfchan g {mr}", f"map_Pm -imfchan b {mr}"]
        mtl.append("")
    paths = [folder / f"{name}.obj", folder / f"{name}.mtl"]
    for path, text in zip(paths, (lines, mtl), strict=True):
        with atomic_path(path) as tmp:
            tmp.write_text("\n".join(text) + "\n")
    return paths


# --- glTF binary ---------------------------------------------------------------------------


class _GltfBuffer:
    """The binary chunk of a glb with its bufferViews and accessors."""

    def __init__(self) -> None:
        self.data = bytearray()
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def view(self, payload: bytes, target: int | None = None) -> int:
        self.data += b"\0" * (-len(self.data) % 4)
        view = {"buffer": 0, "byteOffset": len(self.data), "byteLength": len(payload)}
        if target is not None:
            view["target"] = target
        self.data += payload
        self.views.append(view)
        return len(self.views) - 1

    def accessor(self, array: np.ndarray, kind: str, target: int, bounds: bool = False) -> int:
        array = np.ascontiguousarray(array, np.uint32 if kind == "SCALAR" else np.float32)
        accessor = {
            "bufferView": self.view(array.tobytes(), target),
            "componentType": _GL_UINT if kind == "SCALAR" else _GL_FLOAT,
            "count": len(array),
            "type": kind,
        }
        if bounds:
            accessor["min"] = array.min(axis=0).tolist()
            accessor["max"] = array.max(axis=0).tolist()
        self.accessors.append(accessor)
        return len(self.accessors) - 1


def _glb_bytes(prepared: PreparedMesh, materials, pngs) -> bytes:
    """A glTF 2.0 binary: one node (placement: translation to the mesh centre, Z-up -> Y-up
    rotation and metres-per-unit scale as needed) and one mesh with a primitive per (part, tile),
    each with its own vertices; one material per tile."""
    buffer = _GltfBuffer()
    centre = _centre(prepared)
    primitives = []
    for part in prepared.parts:
        normals = _normals(part)
        for t in range(len(prepared.tiles)):
            faces = part.faces[part.face_tile == t]
            if len(faces) == 0:
                continue
            used, local = np.unique(faces, return_inverse=True)
            uv = part.uv[used] * (1.0, -1.0) + (0.0, 1.0)  # glTF: v = 0 at the top
            attributes = {
                "POSITION": buffer.accessor(
                    part.vertices[used] - centre, "VEC3", _GL_ARRAY_BUFFER, True
                ),
                "NORMAL": buffer.accessor(normals[used], "VEC3", _GL_ARRAY_BUFFER),
                "TEXCOORD_0": buffer.accessor(uv, "VEC2", _GL_ARRAY_BUFFER),
            }
            indices = buffer.accessor(local.reshape(-1), "SCALAR", _GL_ELEMENT_ARRAY_BUFFER)
            primitives.append(
                {"attributes": attributes, "indices": indices, "material": t, "mode": 4}
            )
    images, textures = [], []
    for key in pngs:
        for png in pngs[key]:
            images.append({"bufferView": buffer.view(png), "mimeType": "image/png"})
            textures.append({"sampler": 0, "source": len(images) - 1})
    gltf_materials = []
    for t, material in enumerate(materials):
        pbr = {"baseColorTexture": {"index": t}, "metallicFactor": 0.0}
        if "metallic_roughness" in pngs:
            pbr["metallicRoughnessTexture"] = {"index": len(materials) + t}
            pbr["metallicFactor"] = 1.0
        gltf_materials.append({"name": material, "pbrMetallicRoughness": pbr})
    rotation = (
        np.eye(3) if prepared.up_axis == "Y" else np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]])
    )
    scale = prepared.meters_per_unit
    node = {"name": "mesh", "mesh": 0, "translation": (scale * rotation @ centre).tolist()}
    if prepared.up_axis == "Z":
        node["rotation"] = [-(0.5**0.5), 0.0, 0.0, 0.5**0.5]  # -90 deg about X
    if scale != 1.0:
        node["scale"] = [scale] * 3
    document = {
        "asset": {"version": "2.0", "generator": "gloss-pipeline"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [node],
        "meshes": [{"name": "mesh", "primitives": primitives}],
        "materials": gltf_materials,
        "textures": textures,
        "images": images,
        "samplers": [
            {
                "magFilter": _GL_LINEAR,
                "minFilter": _GL_LINEAR_MIPMAP_LINEAR,
                "wrapS": _GL_REPEAT,
                "wrapT": _GL_REPEAT,
            }
        ],
        "accessors": buffer.accessors,
        "bufferViews": buffer.views,
        "buffers": [{"byteLength": len(buffer.data)}],
    }
    text = json.dumps(document, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 4)
    binary = bytes(buffer.data) + b"\0" * (-len(buffer.data) % 4)
    total = 12 + 8 + len(text) + 8 + len(binary)
    return b"".join(
        [
            struct.pack("<4sII", b"glTF", 2, total),
            struct.pack("<I4s", len(text), b"JSON"),
            text,
            struct.pack("<I4s", len(binary), b"BIN\0"),
            binary,
        ]
    )


# --- USD -----------------------------------------------------------------------------------


def _usd_stage(prepared: PreparedMesh, name: str, materials, textures):
    """An in-memory stage: /<name> (component) with Geometry/part_<i> meshes (positions relative
    to the mesh centre, which goes in a double-precision translate) and Materials/<material>."""
    from pxr import Gf, Kind, Sdf, Usd, UsdGeom, UsdShade, Vt

    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z if prepared.up_axis == "Z" else UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, prepared.meters_per_unit)
    root_path = Sdf.Path("/" + _identifier(name))
    root = UsdGeom.Xform.Define(stage, root_path)
    stage.SetDefaultPrim(root.GetPrim())
    Usd.ModelAPI(root.GetPrim()).SetKind(Kind.Tokens.component)

    bound = [
        _usd_material(stage, root_path.AppendPath(f"Materials/{m}"), t, textures)
        for t, m in enumerate(materials)
    ]
    centre = _centre(prepared)
    geometry = UsdGeom.Scope.Define(stage, root_path.AppendChild("Geometry")).GetPath()
    for i, part in enumerate(prepared.parts):
        mesh = UsdGeom.Mesh.Define(stage, geometry.AppendChild(f"part_{i}"))
        mesh.AddTranslateOp(UsdGeom.XformOp.PrecisionDouble).Set(Gf.Vec3d(*centre.tolist()))
        positions, weld = _weld(part.vertices)
        points = (positions - centre).astype(np.float32)
        mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(points))
        mesh.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(np.stack([points.min(0), points.max(0)])))
        mesh.CreateFaceVertexCountsAttr(
            Vt.IntArray.FromNumpy(np.full(len(part.faces), 3, np.int32))
        )
        mesh.CreateFaceVertexIndicesAttr(
            Vt.IntArray.FromNumpy(weld[part.faces].reshape(-1).astype(np.int32))
        )
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        corners = Vt.IntArray.FromNumpy(part.faces.reshape(-1).astype(np.int32))
        primvars = UsdGeom.PrimvarsAPI(mesh)
        st = primvars.CreatePrimvar(
            "st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.faceVarying
        )
        st.Set(Vt.Vec2fArray.FromNumpy(part.uv.astype(np.float32)))
        st.SetIndices(corners)
        normals = primvars.CreatePrimvar(
            "normals", Sdf.ValueTypeNames.Normal3fArray, UsdGeom.Tokens.faceVarying
        )
        normals.Set(Vt.Vec3fArray.FromNumpy(_normals(part).astype(np.float32)))
        normals.SetIndices(corners)
        binding = UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim())
        tiles_used = np.unique(part.face_tile)
        if len(tiles_used) == 1:
            binding.Bind(bound[int(tiles_used[0])])
            continue
        for t in tiles_used.tolist():
            faces = Vt.IntArray.FromNumpy(np.flatnonzero(part.face_tile == t).astype(np.int32))
            subset = binding.CreateMaterialBindSubset(materials[t], faces, UsdGeom.Tokens.face)
            UsdShade.MaterialBindingAPI.Apply(subset.GetPrim()).Bind(bound[t])
        binding.SetMaterialBindSubsetsFamilyType(UsdGeom.Tokens.partition)
    return stage


def _usd_material(stage, path, t: int, textures):
    """UsdPreviewSurface material reading the tile's textures through `st`."""
    from pxr import Sdf, UsdShade

    material = UsdShade.Material.Define(stage, path)
    surface = UsdShade.Shader.Define(stage, path.AppendChild("PreviewSurface"))
    surface.CreateIdAttr("UsdPreviewSurface")
    reader = UsdShade.Shader.Define(stage, path.AppendChild("TexCoordReader"))
    reader.CreateIdAttr("UsdPrimvarReader_float2")
    reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
    st = reader.CreateOutput("result", Sdf.ValueTypeNames.Float2)

    def texture(child: str, file: str, colour_space: str):
        shader = UsdShade.Shader.Define(stage, path.AppendChild(child))
        shader.CreateIdAttr("UsdUVTexture")
        shader.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(f"./{file}")
        shader.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(st)
        shader.CreateInput("wrapS", Sdf.ValueTypeNames.Token).Set("repeat")
        shader.CreateInput("wrapT", Sdf.ValueTypeNames.Token).Set("repeat")
        shader.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set(colour_space)
        return shader

    albedo = texture("BaseColorTexture", textures["albedo"][t], "sRGB")
    rgb = albedo.CreateOutput("rgb", Sdf.ValueTypeNames.Float3)
    surface.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(rgb)
    if "metallic_roughness" in textures:
        packed = texture("MetallicRoughnessTexture", textures["metallic_roughness"][t], "raw")
        for channel, input_name in (("g", "roughness"), ("b", "metallic")):
            output = packed.CreateOutput(channel, Sdf.ValueTypeNames.Float)
            surface.CreateInput(input_name, Sdf.ValueTypeNames.Float).ConnectToSource(output)
    else:
        surface.CreateInput("metallic", Sdf.ValueTypeNames.Float).Set(0.0)
    shading = surface.CreateOutput("surface", Sdf.ValueTypeNames.Token)
    material.CreateSurfaceOutput().ConnectToSource(shading)
    return material


def _identifier(name: str) -> str:
    from pxr import Tf

    return Tf.MakeValidIdentifier(name)


def _write_usdz(path: Path, name: str, prepared, materials, pngs) -> None:
    """A USDZ package (zip, stored, every member's data 64-byte aligned, the usdc layer first)
    with fixed timestamps, so identical input gives identical bytes (UsdUtils' packager stamps
    the current time)."""
    textures = _texture_names(name, prepared.tiles, pngs, ".png")
    with tempfile.TemporaryDirectory() as scratch:
        layer = Path(scratch) / f"{name}.usdc"
        stage = _usd_stage(prepared, name, materials, textures)  # keeps the layer alive
        stage.GetRootLayer().Export(str(layer))
        members = [(layer.name, layer.read_bytes())]
    for key, per_tile in pngs.items():
        members += list(zip(textures[key], per_tile, strict=True))
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as archive:
        for member, data in members:
            info = zipfile.ZipInfo(member, date_time=_ZIP_TIME)
            info.external_attr = 0o644 << 16
            start = archive.fp.tell() + 30 + len(member.encode()) + 4  # local header + extra id
            padding = -start % 64
            info.extra = struct.pack("<HH", _USDZ_PADDING_ID, padding) + b"\0" * padding
            archive.writestr(info, data)
