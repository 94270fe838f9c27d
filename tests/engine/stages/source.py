"""Read the mesh source (a file, or a generate spec) and write it with a suffix."""

import json

from pydantic import Field

from pipeline import Context, MeshSource, Params, stage


class SourceParams(Params):
    suffix: str = Field("", description="appended to the text")


@stage(inputs={"src": MeshSource()}, outputs={"data": "data.txt"}, params=SourceParams)
def source(ctx: Context[SourceParams]) -> None:
    if ctx.inputs["src"] is not None:
        text = ctx.inputs["src"].read_text()
    else:
        text = json.dumps(ctx.mesh.generate, sort_keys=True)
    ctx.outputs["data"].write_text(text + ctx.params.suffix)
