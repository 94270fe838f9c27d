"""Export the textured asset in the user's own topology, scale and placement.

The texture is the completed one when the DAG has a `complete` stage, else the mesh's own
texture (its ground truth), else none (a plain grey material, said so in the log and in
export.json). Formats: glTF 2.0 binary (.glb, metallic-roughness material with base-colour and,
with PBR channels, metallic-roughness textures), USD (.usdc) and .usdz with a UsdPreviewSurface
material, and OBJ + MTL; textures as 8- or 16-bit PNG or EXR, optionally mipmapped .tx.
Beside the files: `preview.png` (four lit renders and the UV layout) and `turntable.mp4` (H.264,
`turntable_frames` frames), both drawn by pyrender with the exported material.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from pipeline import Context, Input, Params, stage


class ExportParams(Params):
    formats: tuple[Literal["glb", "usdc", "usdz", "obj"], ...] = Field(
        ("glb", "usdc", "usdz", "obj"), min_length=1, description="files to write")
    texture_format: Literal["png8", "png16", "exr"] = Field("png8", description="texture files")
    tx: bool = Field(False, description="also write mipmapped .tx textures")
    name: str = Field("", description="base file name (default: the mesh id)")
    turntable_frames: int = Field(48, ge=1, le=240, description="frames of turntable.mp4 "
                                  "(12 per second)")


@stage(
    inputs={"mesh": "prepare_mesh.mesh", "texture": Input("complete.texture", optional=True)},
    outputs={"asset": "asset/", "preview": "preview.png", "turntable": "turntable.mp4"},
    params=ExportParams,
)
def export(ctx: Context[ExportParams]) -> None:
    import numpy as np

    from stages.figures import save_mp4, save_png
    from stages.geometry.lit import gltf_metallic_roughness, turntable
    from stages.geometry.preview import mesh_preview
    from stages.io.artifacts import write_json
    from stages.io.export import export_mesh
    from stages.io.images import read_image
    from stages.io.mesh_artifact import load_prepared

    prepared = load_prepared(ctx.inputs["mesh"])
    name = ctx.params.name or ctx.mesh.id
    # 1. Which texture: completed, the mesh's own, or none.
    packed = None  # (metallic, roughness, 0), as complete and fill write it
    if ctx.inputs["texture"] is not None:
        folder = ctx.inputs["texture"]
        albedo, source = read_image(folder / "albedo.png")[..., :3], "completed"
        if (folder / "material.png").exists():
            packed = read_image(folder / "material.png", srgb=False)[..., :3]
    elif prepared.texture is not None:
        albedo, source = prepared.texture, "the mesh's own texture"
    else:
        size = prepared.texture_size
        albedo, source = np.full((size, size, 3), 0.5, np.float32), "none (plain grey)"
        ctx.log.warning("no texture to export: add a complete stage to the DAG")
    # 2. The files, and lit renders of what was exported.
    gltf = None if packed is None else gltf_metallic_roughness(packed)
    files = export_mesh(prepared, albedo, ctx.outputs["asset"], name,
                        formats=ctx.params.formats, texture_format=ctx.params.texture_format,
                        metallic_roughness=gltf, tx=ctx.params.tx)
    write_json(ctx.outputs["asset"] / "export.json",
               {"texture": source, "files": [f.name for f in files]})
    save_png(ctx.outputs["preview"], mesh_preview(prepared, texture=albedo, material=packed))
    save_mp4(ctx.outputs["turntable"], turntable(prepared.mesh, albedo, packed,
                                                 frames=ctx.params.turntable_frames))
    ctx.log.info("exported %s with texture: %s", ", ".join(f.name for f in files), source)
