"""Repeat the upstream text `factor` times; also write a folder output."""

from pydantic import Field

from pipeline import Context, Params, stage


class DoubleParams(Params):
    factor: int = Field(2, ge=1, description="repetitions")


@stage(inputs={"data": "source.data"}, outputs={"data": "data.txt", "parts": "parts/"},
       params=DoubleParams)
def double(ctx: Context[DoubleParams]) -> None:
    text = ctx.inputs["data"].read_text()
    ctx.outputs["data"].write_text(text * ctx.params.factor)
    for i in range(ctx.params.factor):
        (ctx.outputs["parts"] / f"part{i}.txt").write_text(f"{i}:{text}")
