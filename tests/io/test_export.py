"""Export: spot comes back from glb / OBJ / USD with its own vertices, faces, UVs and texture;
the glb passes the Khronos validator and the USD usd-core's validators; multi-material and UDIM
meshes round-trip with their own UVs and one texture per tile; output bytes are reproducible."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import trimesh

from stages.geometry.prepare import SourceMesh, SourcePart, prepare_mesh
from stages.io.export import export_mesh, tile_images, usd_validation_errors
from stages.io.images import read_image, write_png
from stages.io.mesh_files import load_mesh_file

REPO = Path(__file__).resolve().parents[2]
VALIDATOR = REPO / ".node" / "node_modules" / "gltf-validator"
VALIDATOR_VERSION = "gltf-validator@2.0.0-dev.3.10"


@pytest.fixture(scope="module")
def gltf_validator():
    """A function path -> Khronos validator report (dict); skips without node."""
    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not on PATH: the Khronos glTF validator runs on node")
    if not VALIDATOR.is_dir():
        npm = shutil.which("npm")
        if npm is None:
            pytest.skip(f"{VALIDATOR_VERSION} is not installed and npm is not on PATH")
        install = [
            npm,
            "install",
            "--silent",
            "--no-audit",
            "--no-fund",
            "--prefix",
            str(REPO / ".node"),
            VALIDATOR_VERSION,
        ]
        if subprocess.run(install, capture_output=True, timeout=300).returncode != 0:
            pytest.skip(f"could not install {VALIDATOR_VERSION} with npm (offline?)")

    def validate(path: Path) -> dict:
        script = Path(__file__).with_name("validate_gltf.js")
        done = subprocess.run(
            [node, str(script), str(VALIDATOR), str(path)],
            capture_output=True,
            text=True,
            timeout=120,
            check=True,
        )
        return json.loads(done.stdout)

    return validate


@pytest.fixture(scope="module")
def spot_export(shared_meshes, tmp_path_factory):
    path = shared_meshes / "spot" / "spot.obj"
    prepared = prepare_mesh(load_mesh_file(path))
    folder = tmp_path_factory.mktemp("spot_export")
    files = export_mesh(prepared, prepared.texture, folder, "spot")
    return trimesh.load(path, process=False), path.with_name("spot_texture.png"), folder, files


def test_spot_export_writes_every_format(spot_export):
    *_, folder, files = spot_export
    names = [f.name for f in files]
    assert names == ["spot.glb", "spot.mtl", "spot.obj", "spot.png", "spot.usdc", "spot.usdz"]
    assert not [p for p in folder.iterdir() if p.name.startswith(".")]  # no temporary leftovers


@pytest.mark.parametrize("fmt", ["glb", "obj"])
def test_spot_reloads_with_its_own_vertices_faces_uvs_and_texture(spot_export, fmt):
    reference, texture, folder, _ = spot_export
    back = trimesh.load(folder / f"spot.{fmt}", process=False, force="mesh")
    assert back.vertices.shape == (3225, 3) and back.faces.shape == (5856, 3)
    corners = back.vertices[back.faces]
    assert np.abs(corners - reference.vertices[reference.faces]).max() < 1e-6
    uv_error = np.abs(back.visual.uv[back.faces] - reference.visual.uv[reference.faces]).max()
    assert uv_error < 1e-6 if fmt == "glb" else uv_error == 0.0
    image = np.asarray(
        back.visual.material.baseColorTexture if fmt == "glb" else back.visual.material.image
    )
    original = np.round(read_image(texture, srgb=False) * 255).astype(np.uint8)
    assert np.array_equal(image[..., :3], original)  # the same 8-bit texture


@pytest.mark.parametrize("fmt", ["usdc", "usdz"])
def test_spot_usd_has_its_topology_uvs_and_texture(spot_export, fmt):
    from pxr import Usd, UsdGeom, UsdShade

    reference, texture, folder, _ = spot_export
    stage = Usd.Stage.Open(str(folder / f"spot.{fmt}"))
    assert UsdGeom.GetStageUpAxis(stage) == "Y" and UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/spot/Geometry/part_0"))
    world = np.asarray(mesh.ComputeLocalToWorldTransform(Usd.TimeCode.Default())).T
    points = np.asarray(mesh.GetPointsAttr().Get(), np.float64) @ world[:3, :3].T + world[:3, 3]
    corners = np.asarray(mesh.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3)
    assert len(points) == 2930 and len(corners) == 5856  # spot.obj's own positions, shared
    assert np.abs(points[corners] - reference.vertices[reference.faces]).max() < 1e-6
    st = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("st")
    assert st.GetInterpolation() == UsdGeom.Tokens.faceVarying
    uv = np.asarray(st.ComputeFlattened()).reshape(-1, 3, 2)
    assert np.abs(uv - reference.visual.uv[reference.faces]).max() < 1e-6
    material = UsdShade.MaterialBindingAPI(mesh.GetPrim()).ComputeBoundMaterial()[0]
    shader = material.ComputeSurfaceSource()[0]
    source = shader.GetInput("diffuseColor").GetConnectedSources()[0][0].source
    asset = UsdShade.Shader(source.GetPrim()).GetInput("file").Get()
    assert asset.resolvedPath  # found next to the layer, or inside the package
    again = load_mesh_file(folder / f"spot.{fmt}").parts[0].base_color[1001]
    assert np.array_equal(again, read_image(texture))


def test_spot_glb_passes_the_khronos_validator(spot_export, gltf_validator):
    report = gltf_validator(spot_export[2] / "spot.glb")
    assert report["issues"]["numErrors"] == 0, report["issues"]["messages"]
    assert (
        report["info"]["totalVertexCount"] == 3225 and report["info"]["totalTriangleCount"] == 5856
    )


@pytest.mark.parametrize("fmt", ["usdc", "usdz"])
def test_spot_usd_passes_usd_cores_validators(spot_export, fmt):
    assert usd_validation_errors(spot_export[2] / f"spot.{fmt}") == []


def test_the_usd_validators_do_report_errors(tmp_path):
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.CreateNew(str(tmp_path / "bare.usda"))  # no up axis, units, default prim
    UsdGeom.Mesh.Define(stage, "/Mesh")
    stage.GetRootLayer().Save()
    errors = usd_validation_errors(tmp_path / "bare.usda")
    assert any("MissingDefaultPrim" in e for e in errors)
    assert any("upAxis" in e for e in errors)


def _tiled_obj(folder: Path) -> Path:
    """Material `red` (one texture) and material `skin` on UDIM tiles 1001 and 1002."""
    rng = np.random.default_rng(4)
    (folder / "tiles.obj").write_text(
        "mtllib tiles.mtl\n"
        "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 2 0 0\nv 2 1 0\nv 3 0 0\nv 3 1 0\n"
        "vt 0.1 0.1\nvt 0.9 0.1\nvt 0.9 0.9\nvt 0.1 0.9\n"
        "vt 1.2 0.2\nvt 1.8 0.2\nvt 1.8 0.8\nvt 1.2 0.8\n"
        "usemtl red\nf 1/1 2/2 3/3 4/4\n"
        "usemtl skin\nf 2/1 5/2 6/3 3/4\nf 5/5 7/6 8/7 6/8\n"
    )
    (folder / "tiles.mtl").write_text(
        "newmtl red\nmap_Kd red.png\nnewmtl skin\nmap_Kd skin.<UDIM>.png\n"
    )
    for name in ("red.png", "skin.1001.png", "skin.1002.png"):
        write_png(folder / name, rng.random((60, 60, 3)))
    return folder / "tiles.obj"


def test_multi_material_udim_mesh_round_trips_with_one_texture_per_tile(tmp_path, gltf_validator):
    source_path = _tiled_obj(tmp_path)
    source = load_mesh_file(source_path)
    # 2 x 2 cells of 64 texels: the 60-texel textures go into the atlas unresampled
    prepared = prepare_mesh(source, atlas_size=128)
    assert sorted((t.material, t.udim) for t in prepared.tiles) == [
        ("red", 1001),
        ("skin", 1001),
        ("skin", 1002),
    ]
    out = tmp_path / "out"
    out.mkdir()
    files = export_mesh(prepared, prepared.texture, out, "tiles", formats=("obj", "glb", "usdc"))
    textures = sorted(f.name for f in files if f.suffix == ".png")
    assert textures == ["tiles_red.png", "tiles_skin.1001.png", "tiles_skin.1002.png"]
    for exported, original in zip(
        textures, ["red.png", "skin.1001.png", "skin.1002.png"], strict=True
    ):
        assert np.array_equal(read_image(out / exported), read_image(tmp_path / original))

    def corner_uv(mesh_source):
        """position -> uv of every face corner, over all parts."""
        table = {}
        for part in mesh_source.parts:
            for p, t in zip(
                part.vertices[part.faces].reshape(-1, 3).tolist(),
                part.uv[part.faces].reshape(-1, 2).tolist(),
                strict=True,
            ):
                table.setdefault(tuple(p), set()).add(tuple(t))
        return table

    expected = corner_uv(source)
    reloaded = load_mesh_file(out / "tiles.obj")
    assert sorted(p.material for p in reloaded.parts) == ["red", "skin_1001", "skin_1002"]
    assert corner_uv(reloaded) == expected  # the user's own UVs, exactly
    assert sum(len(p.faces) for p in reloaded.parts) == 6
    glb = load_mesh_file(out / "tiles.glb")
    assert len(glb.parts) == 3
    for part in glb.parts:
        key = next(k for k in expected if np.allclose(k, part.vertices[0], atol=1e-6))
        assert any(np.allclose(part.uv[0], t, atol=1e-6) for t in expected[key])
    assert gltf_validator(out / "tiles.glb")["issues"]["numErrors"] == 0
    assert usd_validation_errors(out / "tiles.usdc") == []


def test_z_up_centimetre_source_keeps_its_frame_in_usd_and_is_y_up_in_gltf(
    tmp_path, gltf_validator
):
    v = np.array([[0, 0, 0], [2, 0, 0], [2, 0, 3], [0, 0, 3]], float) + np.array([100, 5, 0])
    part = SourcePart("wall", v, [[0, 1, 2], [0, 2, 3]], v[:, [0, 2]] / 3)
    prepared = prepare_mesh(SourceMesh("wall.usda", (part,), up_axis="Z", meters_per_unit=0.01))
    albedo = np.full((4, 4, 3), 0.5, np.float32)
    export_mesh(prepared, albedo, tmp_path, "wall", formats=("glb", "usdc"))
    usd = load_mesh_file(tmp_path / "wall.usdc")
    assert (usd.up_axis, usd.meters_per_unit) == ("Z", 0.01)
    np.testing.assert_allclose(
        np.sort(usd.parts[0].vertices, axis=0), np.sort(v, axis=0), atol=1e-9
    )
    gltf = trimesh.load(tmp_path / "wall.glb", force="mesh", process=False)
    metres_y_up = np.stack([v[:, 0], v[:, 2], -v[:, 1]], axis=1) * 0.01
    np.testing.assert_allclose(gltf.vertices, metres_y_up, atol=1e-7)
    assert gltf_validator(tmp_path / "wall.glb")["issues"]["numErrors"] == 0


def test_metallic_roughness_goes_into_every_format(tmp_path, gltf_validator):
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0]], float)
    prepared = prepare_mesh(SourceMesh("tri.obj", (SourcePart("m", v, [[0, 1, 2]], v[:, :2]),)))
    albedo = np.full((8, 8, 3), 0.2, np.float32)
    packed = np.zeros((8, 8, 3), np.float32)
    packed[..., 1], packed[..., 2] = 0.7, 1.0  # roughness, metallic
    files = export_mesh(prepared, albedo, tmp_path, "tri", metallic_roughness=packed, tx=True)
    assert {f.name for f in files} >= {"tri_m.png", "tri_m_mr.png", "tri_m.tx", "tri_m_mr.tx"}
    assert np.allclose(
        read_image(tmp_path / "tri_m_mr.png", srgb=False)[..., 1:], (0.7, 1.0), atol=1 / 255
    )
    document = json.loads(_glb_json(tmp_path / "tri.glb"))
    assert "metallicRoughnessTexture" in document["materials"][0]["pbrMetallicRoughness"]
    assert gltf_validator(tmp_path / "tri.glb")["issues"]["numErrors"] == 0
    assert "map_Pr -imfchan g tri_m_mr.png" in (tmp_path / "tri.mtl").read_text()
    assert usd_validation_errors(tmp_path / "tri.usdc") == []
    assert usd_validation_errors(tmp_path / "tri.usdz") == []


def _glb_json(path: Path) -> str:
    data = path.read_bytes()
    length = int.from_bytes(data[12:16], "little")
    return data[20 : 20 + length].decode()


def test_export_is_byte_reproducible(spot_export, tmp_path):
    *_, folder, files = spot_export
    prepared = prepare_mesh(load_mesh_file(folder / "spot.obj"))
    again = export_mesh(prepared, prepared.texture, tmp_path, "spot")
    for first, second in zip(files, again, strict=True):
        assert first.read_bytes() == second.read_bytes(), first.name


def test_tile_images_cut_exact_cells_and_resample_otherwise():
    atlas = np.random.default_rng(0).random((128, 128, 3)).astype(np.float32)
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0]], float)
    parts = tuple(
        SourcePart(m, v + i, [[0, 1, 2]], v[:, :2] * 0.5 + 0.25) for i, m in enumerate("ab")
    )
    tiles = prepare_mesh(SourceMesh("ab.obj", parts), atlas_size=128).tiles
    assert tiles[1].offset == (66 / 128, 2 / 128) and tiles[1].scale == 60 / 128
    assert np.array_equal(tile_images(atlas, tiles)[1], atlas[66:126, 66:126])  # exact cell
    double = np.repeat(np.repeat(atlas, 2, axis=0), 2, axis=1)  # the same layout at 256^2
    assert np.array_equal(tile_images(double, tiles)[1], double[132:252, 132:252])
    ramp = np.broadcast_to(np.linspace(0, 1, 100)[None, :, None], (100, 100, 3))  # x / 99
    tile = tile_images(np.ascontiguousarray(ramp, np.float32), tiles)[0]  # cells between texels
    n = round(tiles[0].scale * 100)
    u = tiles[0].offset[0] + tiles[0].scale * (np.arange(n) + 0.5) / n
    assert tile.shape == (n, n, 3) and n == 47
    np.testing.assert_allclose(tile[5, :, 0], (u * 100 - 0.5) / 99, atol=1e-6)  # bilinear


def test_bad_export_arguments_are_explained(spot_export, tmp_path):
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0]], float)
    prepared = prepare_mesh(SourceMesh("tri.obj", (SourcePart("m", v, [[0, 1, 2]], v[:, :2]),)))
    with pytest.raises(
        ValueError, match=r"albedo must be \(H, W, 3\) in the working atlas, got \(4, 4\)"
    ):
        export_mesh(prepared, np.zeros((4, 4)), tmp_path, "x")
    with pytest.raises(ValueError, match=r"unknown export formats \['fbx'\]"):
        export_mesh(prepared, np.zeros((4, 4, 3)), tmp_path, "x", formats=("fbx",))
    nan = np.zeros((4, 4, 3))
    nan[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="albedo has NaN or infinite texels"):
        export_mesh(prepared, nan, tmp_path, "x")
