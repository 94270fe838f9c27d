"""An all-meshes stage: one line per mesh."""

from pipeline import Context, stage


@stage(inputs={"data": "double.data"}, outputs={"summary": "summary.txt"}, scope="all_meshes")
def summary(ctx: Context) -> None:
    lines = [f"{m}: {len(p.read_text())}" for m, p in sorted(ctx.inputs["data"].items())]
    ctx.outputs["summary"].write_text("\n".join(lines))
