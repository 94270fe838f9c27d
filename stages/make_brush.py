"""make_brush: a reference brush (paper 4.1) for the fill stage, from one of three sources.

- `source: view`: a view of the mesh, from its back-projected partial texture; patches over the
  whole known region, or only on the faces listed in `faces` (user-guided mode). The view's
  camera renders the global reference image.
- `source: material`: a PBR material folder (`material`: albedo, optionally normal, roughness,
  metallic maps, recognised by file name) tiled over a flat square; with roughness or metallic
  maps the brush also carries the packed (metallic, roughness, 0) material channel.
- `source: mesh`: the texture of a prepared mesh; wire `mesh` to another mesh's artifact
  (`inputs: {mesh: {from: prepare_mesh.mesh, mesh: spot}}`) for texture transfer. `texture`
  names a texture folder of that mesh (`albedo.png`, as `complete` and `fill` write it) to
  sample instead of the mesh's own texture, and `faces` restricts the patches to a region of
  it (what `gloss serve` does for a brush from the current texture).

Output: `brush`, a folder (patches.npz + brush.json) that `stages.apps.brush.load_brush` reads.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from pipeline import Context, ExternalPath, Input, Params, stage


class MakeBrushParams(Params):
    source: Literal["view", "material", "mesh"] = Field(
        "view", description="what the patches come from"
    )
    view: str | None = Field(
        None, description="view id for source 'view' (default: the first partial texture)"
    )
    faces: ExternalPath | None = Field(
        None, description="source 'view' or 'mesh': face list file restricting the patches "
        "(user-guided)"
    )
    texture: ExternalPath | None = Field(
        None, description="source 'mesh': a texture folder of the mesh (albedo.png, as "
        "complete and fill write) instead of the mesh's own texture"
    )
    material: ExternalPath | None = Field(
        None, description="source 'material': folder with albedo (+ normal, roughness, metallic)"
    )
    tiles_per_unit: float = Field(4.0, gt=0.0, description="material repeats per unit length")
    patches: int = Field(64, ge=1, description="patches in the brush")
    resolution: int = Field(64, ge=8, description="patch side in px (the model's patch size)")
    distance: float = Field(0.25, gt=0.0, description="camera distance from the surface")
    min_known: float = Field(
        0.9, ge=0.0, le=1.0, description="source 'view': least known fraction of a patch"
    )

    @model_validator(mode="after")
    def _source_inputs(self) -> MakeBrushParams:
        if self.source == "material" and self.material is None:
            raise ValueError("source 'material' needs material: the folder of the maps")
        if self.source != "material" and self.material is not None:
            raise ValueError(f"material is only read by source 'material', not {self.source!r}")
        if self.source != "view" and self.view is not None:
            raise ValueError(f"view is only read by source 'view', not {self.source!r}")
        if self.source == "material" and self.faces is not None:
            raise ValueError("faces are read by sources 'view' and 'mesh', not 'material'")
        if self.source != "mesh" and self.texture is not None:
            raise ValueError(f"texture is only read by source 'mesh', not {self.source!r}")
        return self


@stage(
    inputs={
        "mesh": "prepare_mesh.mesh",
        "partial_textures": Input("backproject.partial_textures", optional=True),
        "cameras": Input("sample_cameras.cameras", optional=True),
    },
    outputs={"brush": "brush/"},
    params=MakeBrushParams,
)
def make_brush(ctx: Context[MakeBrushParams]) -> None:
    """Sample a brush's reference patches from a view, a material or a textured mesh."""
    import json
    from pathlib import Path

    from stages.apps.artifacts import (
        read_camera,
        read_faces,
        read_partial_view,
        read_texture_folder,
    )
    from stages.apps.brush import (
        PatchSampling,
        brush_from_material,
        brush_from_mesh,
        brush_from_view,
        read_material_folder,
        save_brush,
        view_reference,
    )
    from stages.geometry.raycast import RayCaster
    from stages.io.mesh_artifact import load_prepared

    p = ctx.params
    sampling = PatchSampling(
        count=p.patches, resolution=p.resolution, distance=p.distance, min_known=p.min_known
    )
    if p.source == "material":
        brush = brush_from_material(
            read_material_folder(p.material), ctx.rng, sampling, p.tiles_per_unit
        )
    elif p.source == "mesh":
        prepared = load_prepared(ctx.inputs["mesh"])
        texture = (prepared.texture if p.texture is None
                   else read_texture_folder(p.texture).albedo)
        brush = brush_from_mesh(prepared.mesh, texture, ctx.rng, sampling,
                                faces=None if p.faces is None else read_faces(p.faces))
    else:
        folder, cameras = ctx.inputs["partial_textures"], ctx.inputs["cameras"]
        if folder is None or cameras is None:
            raise ValueError(
                "source 'view' needs the partial_textures and cameras inputs: add backproject "
                "and sample_cameras to the DAG, or use source 'material' or 'mesh'"
            )
        view_id = p.view or json.loads((Path(folder) / "index.json").read_text())["views"][0]
        mesh = load_prepared(ctx.inputs["mesh"]).mesh
        caster = RayCaster(mesh)
        view = read_partial_view(folder, view_id)
        reference = view_reference(
            mesh, caster, read_camera(cameras, view_id), view.texture, view.alpha
        )
        faces = None if p.faces is None else read_faces(p.faces)
        brush = brush_from_view(
            mesh,
            caster,
            view.texture,
            view.alpha,
            view.face_weights,
            reference,
            ctx.rng,
            sampling,
            faces,
        )
    ctx.log.info("brush from %s: %d patches of %d px", brush.source, brush.count, brush.resolution)
    save_brush(ctx.outputs["brush"], brush)
