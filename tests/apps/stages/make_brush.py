"""The real make_brush stage, declared in this package (a DAG takes its stages from one)."""

from pipeline import Context, stage
from stages.make_brush import MakeBrushParams
from stages.make_brush import make_brush as real


@stage(inputs={"mesh": "prepare_mesh.mesh"}, outputs={"brush": "brush/"}, params=MakeBrushParams)
def make_brush(ctx: Context[MakeBrushParams]) -> None:
    real.fn(ctx)
