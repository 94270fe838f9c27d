"""One view's back-projected partial texture and the cameras (backproject.partial_textures and
sample_cameras.cameras of tests/apps/upstream.py), for a brush from a region of a view. With the
`delight` stand-in in the DAG, its image is this stage's input, as delight's is backproject's
(the partial texture is made from the same camera and texture, not read back from the PNG)."""

import shutil
import tempfile
from pathlib import Path

from pipeline import Context, Input, stage
from stages.io.artifacts import index_views
from stages.io.mesh_artifact import load_prepared
from tests.apps.upstream import VIEW, write_view_artifacts


@stage(
    inputs={"mesh": "prepare_mesh.mesh",
            "delit_views": Input("delight.delit_views", optional=True)},
    outputs={"partial_textures": "partial_textures/", "cameras": "cameras.json"},
)
def views(ctx: Context) -> None:
    delit = ctx.inputs["delit_views"]
    if delit is not None and index_views(delit) != [VIEW]:
        raise ValueError(f"the delight stand-in must list the one view {VIEW}, got "
                         f"{index_views(delit)}")
    size = int((ctx.mesh.generate or {}).get("size", 48))
    with tempfile.TemporaryDirectory() as tmp:
        paths = write_view_artifacts(Path(tmp), load_prepared(ctx.inputs["mesh"]).mesh, size)
        shutil.copytree(
            paths["partial_textures"], ctx.outputs["partial_textures"], dirs_exist_ok=True
        )
        shutil.copyfile(paths["cameras"], ctx.outputs["cameras"])
