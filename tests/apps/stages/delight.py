"""The de-lit image of the one test view (delight.delit_views: `<view>/albedo.png` and an
index.json): the image whose back-projection the `views` stand-in writes, so that `gloss serve`
finds a view's image by lineage, as it does backproject's input in a real DAG."""

from pipeline import Context, stage
from stages.io.mesh_artifact import load_prepared
from tests.apps.upstream import write_view_image


@stage(inputs={"mesh": "prepare_mesh.mesh"}, outputs={"delit_views": "delit_views/"})
def delight(ctx: Context) -> None:
    size = int((ctx.mesh.generate or {}).get("size", 48))
    write_view_image(ctx.outputs["delit_views"], load_prepared(ctx.inputs["mesh"]).mesh, size)
