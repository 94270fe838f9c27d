"""A warm stage like a model stage: declares a GPU, loads a "model" once per worker through
`ctx.warm`, applies it to the upstream text and logs where it ran."""

from pipeline import Context, Resources, stage
from tests.engine.stages.node import where


def _load_model() -> dict[str, str]:
    """A stand-in for loading weights: a character table."""
    return {c: c.upper() for c in "abcdefghijklmnopqrstuvwxyz"}


@stage(inputs={"data": "node.out"}, outputs={"out": "out.txt"}, resources=Resources(gpus=1),
       warm=True)
def warmnode(ctx: Context) -> None:
    model = ctx.warm("test-model-v1", _load_model)
    ctx.log.info("ran on %s", where())
    text = ctx.inputs["data"].read_text()
    ctx.outputs["out"].write_text("".join(model.get(c, c) for c in text))
