"""Reverse the upstream text; log where it ran (Ray node id, or "local", and the pid)."""

import os
import sys

from pipeline import Context, stage


def where() -> str:
    """'node=<Ray node id or local> pid=<pid> actor=<Ray actor id or None>'."""
    ray = sys.modules.get("ray")
    if ray is not None and ray.is_initialized():
        runtime = ray.get_runtime_context()
        return f"node={runtime.get_node_id()} pid={os.getpid()} actor={runtime.get_actor_id()}"
    return f"node=local pid={os.getpid()} actor=None"


@stage(inputs={"data": "source.data"}, outputs={"out": "out.txt"})
def node(ctx: Context) -> None:
    ctx.log.info("ran on %s", where())
    ctx.outputs["out"].write_text(ctx.inputs["data"].read_text()[::-1])
