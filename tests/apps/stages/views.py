"""One view's back-projected partial texture and the cameras (backproject.partial_textures and
sample_cameras.cameras of tests/apps/upstream.py), for a brush from a region of a view."""

import shutil
import tempfile
from pathlib import Path

from pipeline import Context, stage
from stages.io.mesh_artifact import load_prepared
from tests.apps.upstream import write_view_artifacts


@stage(
    inputs={"mesh": "prepare_mesh.mesh"},
    outputs={"partial_textures": "partial_textures/", "cameras": "cameras.json"},
)
def views(ctx: Context) -> None:
    size = int((ctx.mesh.generate or {}).get("size", 48))
    with tempfile.TemporaryDirectory() as tmp:
        paths = write_view_artifacts(Path(tmp), load_prepared(ctx.inputs["mesh"]).mesh, size)
        shutil.copytree(
            paths["partial_textures"], ctx.outputs["partial_textures"], dirs_exist_ok=True
        )
        shutil.copyfile(paths["cameras"], ctx.outputs["cameras"])
