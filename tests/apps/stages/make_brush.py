"""The real make_brush stage, declared in this package (a DAG takes its stages from one); its
view inputs come from the stand-in `views` stage when the DAG has it."""

from pipeline import Context, Input, stage
from stages.make_brush import MakeBrushParams
from stages.make_brush import make_brush as real


@stage(
    inputs={
        "mesh": "prepare_mesh.mesh",
        "partial_textures": Input("views.partial_textures", optional=True),
        "cameras": Input("views.cameras", optional=True),
    },
    outputs={"brush": "brush/"},
    params=MakeBrushParams,
)
def make_brush(ctx: Context[MakeBrushParams]) -> None:
    real.fn(ctx)
