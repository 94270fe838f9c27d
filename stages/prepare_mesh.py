"""Prepare a mesh for texturing: load and check it, normalise it into the unit cube, and apply
the UV policy (the user's own UVs are kept exactly; only a mesh without UVs is unwrapped).

The source is the mesh file named in the DAG (hashed together with the MTL and textures it
references) or a `generate` spec for a procedural mesh, e.g. `{shape: urchin, seed: 1}` (shapes:
bumpy_sphere, urchin, creased_torus, scaled_cylinder; other keys go to the shape function).
Outputs: the prepared mesh (working mesh, original topology for export, any existing texture as
ground truth), a JSON report of what was found, and a preview (renders and the UV layout).
"""

from __future__ import annotations

from pydantic import Field

from pipeline import Context, ExternalPath, MeshSource, Params, stage


def _companions(path):
    from stages.io.mesh_files import companion_files

    return companion_files(path)


class PrepareMeshParams(Params):
    texture_size: int = Field(1024, ge=32, le=8192, description="side of the textures later "
                              "stages make for this mesh (views, partial textures, completion)")
    atlas_size: int = Field(2048, ge=64, le=16384, description="side of the working atlas when "
                            "several materials or UDIM tiles are packed into one")
    normal_map: ExternalPath | None = Field(None, description="optional tangent-space normal "
                                            "map T_N (replaces one the file references)")
    unwrap_time_limit_s: float = Field(120.0, gt=0, description="xatlas time limit for a mesh "
                                       "without UVs")


@stage(
    inputs={"source": MeshSource(companions=_companions)},
    outputs={"mesh": "mesh/", "report": "report.json", "preview": "preview.png"},
    params=PrepareMeshParams,
)
def prepare_mesh(ctx: Context[PrepareMeshParams]) -> None:
    from stages.figures import save_png
    from stages.geometry.prepare import prepare_mesh as prepare
    from stages.geometry.preview import mesh_preview
    from stages.io.artifacts import write_json
    from stages.io.images import read_image
    from stages.io.mesh_artifact import save_prepared
    from stages.io.mesh_files import load_mesh_file

    p = ctx.params
    # 1. The source: a file, or a procedural shape.
    if ctx.mesh.path is not None:
        source = load_mesh_file(ctx.mesh.path)
    else:
        source = _generated(ctx.mesh.id, ctx.mesh.generate)
    if p.normal_map is not None:
        source = _with_normal_map(source, read_image(p.normal_map, srgb=False))
    # 2. Checks, normalisation, UV policy.
    prepared = prepare(source, texture_size=p.texture_size, atlas_size=p.atlas_size,
                       unwrap_time_limit_s=p.unwrap_time_limit_s)
    save_prepared(ctx.outputs["mesh"], prepared)
    write_json(ctx.outputs["report"], prepared.report)
    save_png(ctx.outputs["preview"], mesh_preview(prepared))
    r = prepared.report
    ctx.log.info("%s: %d faces, %d UV charts, coverage %.3f, problems: %s", source.name,
                 r["working_faces"], r["uv_charts"], r["uv_coverage"],
                 "; ".join(r["problems"]) or "none")


def _generated(mesh_id: str, spec: dict):
    import numpy as np

    from stages.geometry.prepare import SourceMesh, SourcePart
    from stages.geometry.shapes import SHAPES

    spec = dict(spec)
    shape = spec.pop("shape", None)
    if shape not in SHAPES:
        raise ValueError(f"mesh {mesh_id!r}: generate.shape must be one of {sorted(SHAPES)}, "
                         f"got {shape!r}")
    seed = spec.pop("seed", 0)
    try:
        mesh = SHAPES[shape](np.random.default_rng(seed), **spec)
    except TypeError as exc:
        raise ValueError(f"mesh {mesh_id!r}: bad generate settings for {shape}: {exc}") from None
    return SourceMesh(f"procedural:{shape} seed={seed}", (SourcePart(shape, *mesh),))


def _with_normal_map(source, normal_rgb):
    import dataclasses

    if normal_rgb.shape[2] < 3:
        raise ValueError("normal_map must be an RGB tangent-space normal map")
    tangent = normal_rgb[..., :3] * 2.0 - 1.0
    parts = tuple(dataclasses.replace(p, normal_map={1001: tangent}) for p in source.parts)
    return dataclasses.replace(source, parts=parts)
