"""Fails for the meshes listed in its parameter."""

from pipeline import Context, Params, stage


class FailParams(Params):
    fail_for: tuple[str, ...] = ()


@stage(inputs={"data": "source.data"}, outputs={"out": "out.txt"}, params=FailParams)
def fail(ctx: Context[FailParams]) -> None:
    if ctx.mesh.id in ctx.params.fail_for:
        raise RuntimeError(f"asked to fail for {ctx.mesh.id}")
    ctx.outputs["out"].write_text("ok")
