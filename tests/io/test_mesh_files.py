"""Mesh files in: OBJ with materials and UDIM textures, PLY, STL, USD (subsets, transforms,
polygons, packaged USDZ textures), companion files, and a clear error for each bad file."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from stages.geometry.prepare import MeshError, prepare_mesh
from stages.io.images import read_image, write_png
from stages.io.mesh_files import companion_files, load_mesh_file

MULTI_OBJ = """mtllib two.mtl
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
v 2 0 0
v 2 1 0
vt 0 0
vt 1 0
vt 1 1
vt 0 1
usemtl red
f 1/1 2/2 3/3 4/4
usemtl blue
f 2/1 5/2 6/3 3/4
"""
MULTI_MTL = """newmtl red
Kd 1 1 1
map_Kd -s 1 1 1 red.png
newmtl blue
map_Kd textures/blue.png
"""


@pytest.fixture
def multi_obj(tmp_path):
    (tmp_path / "two.obj").write_text(MULTI_OBJ)
    (tmp_path / "two.mtl").write_text(MULTI_MTL)
    (tmp_path / "textures").mkdir()
    rng = np.random.default_rng(0)
    write_png(tmp_path / "red.png", rng.random((8, 8, 3)))
    write_png(tmp_path / "textures" / "blue.png", rng.random((4, 4, 3)))
    return tmp_path / "two.obj"


def test_multi_material_obj_loads_one_part_per_material_with_its_texture(multi_obj):
    source = load_mesh_file(multi_obj)
    parts = {p.material: p for p in source.parts}
    assert sorted(parts) == ["blue", "red"]
    red = parts["red"]
    assert red.vertices.shape == (4, 3) and red.faces.shape == (2, 3)
    np.testing.assert_array_equal(red.uv, red.vertices[:, :2])  # vt k sits at v k here
    np.testing.assert_array_equal(red.base_color[1001], read_image(multi_obj.parent / "red.png"))
    assert parts["blue"].base_color[1001].shape == (4, 4, 3) and not red.udim
    assert companion_files(multi_obj) == sorted(
        p.resolve()
        for p in [
            multi_obj.with_suffix(".mtl"),
            multi_obj.parent / "red.png",
            multi_obj.parent / "textures" / "blue.png",
        ]
    )


def test_udim_textures_are_read_per_tile(tmp_path):
    (tmp_path / "u.obj").write_text(
        "mtllib u.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\n"
        "vt 0.1 0.1\nvt 0.9 0.1\nvt 0.1 0.9\nvt 1.1 0.1\nvt 1.9 0.1\nvt 1.1 0.9\n"
        "usemtl skin\nf 1/1 2/2 3/3\nf 2/4 4/5 3/6\n"
    )
    (tmp_path / "u.mtl").write_text("newmtl skin\nmap_Kd tex.<UDIM>.png\n")
    for tile in (1001, 1002):
        write_png(tmp_path / f"tex.{tile}.png", np.full((4, 4, 3), (tile - 1000) / 4))
    part = load_mesh_file(tmp_path / "u.obj").parts[0]
    assert part.udim and sorted(part.base_color) == [1001, 1002]
    np.testing.assert_array_equal(part.base_color[1002], read_image(tmp_path / "tex.1002.png"))
    assert [p.name for p in companion_files(tmp_path / "u.obj")] == [
        "tex.1001.png",
        "tex.1002.png",
        "u.mtl",
    ]


def test_missing_texture_is_noted_not_fatal(multi_obj):
    (multi_obj.parent / "red.png").unlink()
    source = load_mesh_file(multi_obj)
    assert any("red.png not found" in note for note in source.notes)
    assert {p.material: bool(p.base_color) for p in source.parts} == {"red": False, "blue": True}


def test_ply_keeps_uvs_and_stl_has_none(shared_meshes, tmp_path):
    spot = trimesh.load(shared_meshes / "spot" / "spot.obj", process=False)
    spot.export(tmp_path / "spot.ply")
    spot.export(tmp_path / "spot.stl")
    ply = load_mesh_file(tmp_path / "spot.ply").parts[0]
    np.testing.assert_allclose(ply.vertices[ply.faces], spot.vertices[spot.faces], atol=1e-6)
    np.testing.assert_array_equal(ply.uv, spot.visual.uv)  # written as doubles
    stl = load_mesh_file(tmp_path / "spot.stl").parts[0]
    assert stl.uv is None and stl.faces.shape == (5856, 3)


def test_gltf_companions_are_its_external_buffers_and_images(tmp_path):
    document = {
        "asset": {"version": "2.0"},
        "buffers": [{"uri": "mesh.bin", "byteLength": 0}],
        "images": [{"uri": "tex%20a.png"}, {"uri": "data:image/png;base64,AAAA"}],
    }
    (tmp_path / "m.gltf").write_text(json.dumps(document))
    (tmp_path / "mesh.bin").write_bytes(b"")
    (tmp_path / "tex a.png").write_bytes(b"")
    names = [p.name for p in companion_files(tmp_path / "m.gltf")]
    assert names == ["mesh.bin", "tex a.png"]


def _usd_scene(folder, packaged: bool = False):
    """Z-up, centimetres, a translated quad + pentagon, each bound to its own textured material
    through a GeomSubset; st is faceVarying and indexed."""
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade, UsdUtils, Vt

    for name, value in (("red", 0.25), ("blue", 0.75)):
        write_png(folder / f"{name}.png", np.full((2, 2, 3), value))
    stage = Usd.Stage.CreateNew(str(folder / "scene.usda"))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 0.01)
    world = UsdGeom.Xform.Define(stage, "/World")
    world.AddTranslateOp().Set(Gf.Vec3d(10, 0, 0))
    stage.SetDefaultPrim(world.GetPrim())
    mesh = UsdGeom.Mesh.Define(stage, "/World/Shape")
    mesh.CreatePointsAttr(
        [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (2, 0, 0), (2.5, 0.5, 0), (2, 1, 0)]
    )
    mesh.CreateFaceVertexCountsAttr([4, 5])
    mesh.CreateFaceVertexIndicesAttr([0, 1, 2, 3, 1, 4, 5, 6, 2])
    st = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar(
        "st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.faceVarying
    )
    st.Set(Vt.Vec2fArray([(0, 0), (0.5, 0), (0.5, 1), (0, 1), (1, 0), (1, 0.5), (1, 1)]))
    st.SetIndices(Vt.IntArray([0, 1, 2, 3, 1, 4, 5, 6, 2]))
    binding = UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim())
    for i, name in enumerate(("Red", "Blue")):
        material = UsdShade.Material.Define(stage, f"/World/Looks/{name}")
        surface = UsdShade.Shader.Define(stage, f"/World/Looks/{name}/Surface")
        surface.CreateIdAttr("UsdPreviewSurface")
        texture = UsdShade.Shader.Define(stage, f"/World/Looks/{name}/Texture")
        texture.CreateIdAttr("UsdUVTexture")
        texture.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(f"./{name.lower()}.png")
        rgb = texture.CreateOutput("rgb", Sdf.ValueTypeNames.Float3)
        surface.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(rgb)
        material.CreateSurfaceOutput().ConnectToSource(
            surface.CreateOutput("surface", Sdf.ValueTypeNames.Token)
        )
        subset = binding.CreateMaterialBindSubset(name, Vt.IntArray([i]), UsdGeom.Tokens.face)
        UsdShade.MaterialBindingAPI.Apply(subset.GetPrim()).Bind(material)
    stage.GetRootLayer().Save()
    if not packaged:
        return folder / "scene.usda"
    assert UsdUtils.CreateNewUsdzPackage(
        Sdf.AssetPath(str(folder / "scene.usda")), str(folder / "scene.usdz")
    )
    (folder / "red.png").unlink()  # only the package's copies remain
    (folder / "blue.png").unlink()
    return folder / "scene.usdz"


@pytest.mark.parametrize("packaged", [False, True], ids=["usda", "usdz"])
def test_usd_subsets_transforms_polygons_and_textures(tmp_path, packaged):
    source = load_mesh_file(_usd_scene(tmp_path, packaged))
    assert (source.up_axis, source.meters_per_unit) == ("Z", 0.01)
    red, blue = source.parts
    assert (red.material, blue.material) == ("Red", "Blue")
    assert red.faces.shape == (2, 3) and blue.faces.shape == (3, 3)  # quad and pentagon fans
    assert red.vertices[:, 0].min() == 10.0 and blue.vertices[:, 0].max() == 12.5  # translated
    corners = dict(
        zip(
            map(tuple, blue.vertices[blue.faces].reshape(-1, 3)[:, :2]),
            map(tuple, blue.uv[blue.faces].reshape(-1, 2)),
            strict=True,
        )
    )
    assert corners[(12.5, 0.5)] == (1.0, 0.5) and corners[(11.0, 0.0)] == (0.5, 0.0)
    np.testing.assert_allclose(red.base_color[1001], 0.25, atol=3e-3)  # 8-bit sRGB
    np.testing.assert_allclose(blue.base_color[1001], 0.75, atol=3e-3)


def test_usd_companions_are_its_textures(tmp_path):
    assert [p.name for p in companion_files(_usd_scene(tmp_path))] == ["blue.png", "red.png"]


def test_bad_files_have_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"mesh file .*gone.obj does not exist: check"):
        load_mesh_file(tmp_path / "gone.obj")
    with pytest.raises(MeshError, match=r"unsupported mesh format '.fbx'; supported are .obj, "):
        load_mesh_file(tmp_path / "model.fbx")
    (tmp_path / "broken.glb").write_bytes(b"glTF\x02\x00\x00\x00garbage")
    with pytest.raises(MeshError, match=r"broken.glb: cannot read it as .glb: .*check that the"):
        load_mesh_file(tmp_path / "broken.glb")
    (tmp_path / "noise.obj").write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(MeshError, match=r"noise.obj: not an OBJ file: it holds binary data"):
        load_mesh_file(tmp_path / "noise.obj")
    (tmp_path / "broken.usda").write_text("#usda 1.0\n(\n  this is not usd\n")
    with pytest.raises(MeshError, match=r"broken.usda: usd-core cannot open it"):
        load_mesh_file(tmp_path / "broken.usda")


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", r"empty.obj: the mesh is empty \(no vertices\)"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\n", r"empty.obj: the mesh has 3 vertices but no faces"),
        ("v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n", r"empty.obj: 1 vertices .* NaN or infinite"),
    ],
    ids=["empty", "no-faces", "nan-vertex"],
)
def test_bad_meshes_in_files_are_named_in_the_error(tmp_path, text, message):
    (tmp_path / "empty.obj").write_text(text)
    with pytest.raises(MeshError, match=message):
        prepare_mesh(load_mesh_file(tmp_path / "empty.obj"))


@pytest.mark.parametrize("left_handed", [False, True], ids=["right", "left"])
@pytest.mark.parametrize("plane", ["xy", "yz"])
def test_usd_concave_polygons_are_triangulated_inside_themselves(tmp_path, left_handed, plane):
    from pxr import Usd, UsdGeom, Vt

    # A dart (concave quad, reflex corner 1), an L (concave hexagon, reflex corner 4), a star
    # (ten corners, five reflex) and a convex pentagon, wound counter-clockwise seen from +z in
    # the plane z = 0 (xy), or, a tenth the size, from +x in the plane x = 0 (yz: the polygons'
    # normals along x and shorter than 1).
    dart = [(0, 0), (1, 0.4), (2, 0), (1, 2)]
    ell = [(3, 0), (5, 0), (5, 1), (4, 1), (4, 3), (3, 3)]
    star = [(7 + (1.0 if k % 2 == 0 else 0.4) * np.cos(np.pi / 2 + k * np.pi / 5),
             1 + (1.0 if k % 2 == 0 else 0.4) * np.sin(np.pi / 2 + k * np.pi / 5))
            for k in range(10)]
    pentagon = [(9, 0), (10, 0), (10.5, 1), (9.5, 1.8), (8.5, 1)]
    rings = [dart, ell, star, pentagon]
    rings = [r[::-1] for r in rings] if left_handed else rings  # clockwise in a left-handed mesh
    stage = Usd.Stage.CreateNew(str(tmp_path / "concave.usda"))
    mesh = UsdGeom.Mesh.Define(stage, "/Shapes")
    scale, axis = (1.0, 2) if plane == "xy" else (0.1, 0)
    flat = [(scale * x, scale * y) for r in rings for x, y in r]
    mesh.CreatePointsAttr(Vt.Vec3fArray(
        [(x, y, 0.0) if plane == "xy" else (0.0, x, y) for x, y in flat]))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray([len(r) for r in rings]))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray(list(range(sum(map(len, rings))))))
    if left_handed:
        mesh.CreateOrientationAttr(UsdGeom.Tokens.leftHanded)
    stage.GetRootLayer().Save()

    (part,) = load_mesh_file(tmp_path / "concave.usda").parts
    assert len(part.faces) == sum(len(r) - 2 for r in rings)
    corners = part.vertices[part.faces]  # (T, 3, 3)
    normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])[:, axis]
    assert (normal > 0).all()  # every triangle keeps the polygons' winding (+z, or +x)
    areas = normal / 2 / scale**2
    start = 0
    for ring in rings:
        x, y = np.array(ring, dtype=np.float64).T
        polygon = abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))) / 2
        n = len(ring) - 2
        # triangles that cover the polygon exactly once: no overlap, nothing outside it
        np.testing.assert_allclose(areas[start:start + n].sum(), polygon, rtol=1e-5)
        start += n
