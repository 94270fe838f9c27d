"""Copy the mesh file's bytes, tagged with a parameter."""

from pipeline import Context, MeshSource, Params, stage


class FirstParams(Params):
    p: int = 0


@stage(inputs={"src": MeshSource()}, outputs={"out": "out.txt"}, params=FirstParams)
def first(ctx: Context[FirstParams]) -> None:
    ctx.outputs["out"].write_bytes(ctx.inputs["src"].read_bytes() + b"%d" % ctx.params.p)
