"""Writes the prepared bumpy ball, textured, at the size the mesh's `generate` spec names; with
`mesh: fish` in the spec, the repo's fish (dags/assets/fish); a mesh given by its file (an
upload of gloss serve) is that file, at 48 texels."""

from pathlib import Path

from pipeline import Context, MeshSource, stage
from stages.geometry.prepare import prepare_mesh as prepare
from stages.io.mesh_artifact import save_prepared
from stages.io.mesh_files import load_mesh_file
from tests.apps.scenes import bumpy_ball, true_texture
from tests.apps.upstream import write_prepared

FISH = Path(__file__).resolve().parents[3] / "dags" / "assets" / "fish" / "fish.obj"


@stage(inputs={"source": MeshSource()}, outputs={"mesh": "mesh/"})
def prepare_mesh(ctx: Context) -> None:
    spec = ctx.mesh.generate or {}
    size = int(spec.get("size", 48))
    if ctx.mesh.path is not None or spec.get("mesh") == "fish":
        source = load_mesh_file(ctx.mesh.path or FISH)
        save_prepared(ctx.outputs["mesh"], prepare(source, texture_size=size))
    else:
        write_prepared(ctx.outputs["mesh"], bumpy_ball(), true_texture(size), size)
