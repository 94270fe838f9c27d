"""Write the length of the upstream text rounded down to `bucket` (for early-cutoff tests)."""

from pydantic import Field

from pipeline import Context, Params, stage


class LengthParams(Params):
    bucket: int = Field(1000, ge=1)


@stage(inputs={"data": "double.data"}, outputs={"length": "length.txt"}, params=LengthParams)
def length(ctx: Context[LengthParams]) -> None:
    n = len(ctx.inputs["data"].read_text())
    ctx.outputs["length"].write_text(str(n // ctx.params.bucket))
