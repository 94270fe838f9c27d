"""Upper-case the upstream text, and append the mesh id to a file each time it executes (so a
test can tell a run restored from one that executed)."""

from pydantic import Field

from pipeline import Context, Params, stage


class CountedParams(Params):
    record: str = Field(description="file each execution appends its mesh id to")


@stage(inputs={"data": "double.data"}, outputs={"out": "out.txt"}, params=CountedParams)
def counted(ctx: Context[CountedParams]) -> None:
    with open(ctx.params.record, "a") as f:
        f.write(f"{ctx.mesh.id}\n")
    ctx.outputs["out"].write_text(ctx.inputs["data"].read_text().upper())
