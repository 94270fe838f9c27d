"""Downstream of `length`: records the upstream value and a random number from ctx.rng."""

from pipeline import Context, Input, stage


@stage(inputs={"length": "length.length", "extra": Input("nothing.out", optional=True)},
       outputs={"out": "out.txt"})
def tail(ctx: Context) -> None:
    value = ctx.inputs["length"].read_text()
    ctx.outputs["out"].write_text(f"{value} {ctx.rng.integers(1 << 30)} {ctx.inputs['extra']}")
