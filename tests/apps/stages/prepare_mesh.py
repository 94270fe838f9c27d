"""Writes the prepared bumpy ball, textured, at the size the mesh's `generate` spec names."""

from pipeline import Context, MeshSource, stage
from tests.apps.scenes import bumpy_ball, true_texture
from tests.apps.upstream import write_prepared


@stage(inputs={"source": MeshSource()}, outputs={"mesh": "mesh/"})
def prepare_mesh(ctx: Context) -> None:
    size = int(ctx.mesh.generate["size"])
    write_prepared(ctx.outputs["mesh"], bumpy_ball(), true_texture(size), size)
