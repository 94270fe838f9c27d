"""Append a parameter to the upstream bytes."""

from pipeline import Context, Params, stage


class ChainParams(Params):
    p: int = 0


@stage(inputs={"data": "first.out"}, outputs={"out": "out.txt"}, params=ChainParams)
def chain(ctx: Context[ChainParams]) -> None:
    ctx.outputs["out"].write_bytes(ctx.inputs["data"].read_bytes()[-64:] + b"%d" % ctx.params.p)
