"""Kills its own worker process the first time it runs for a mesh, then succeeds (Ray retries).

The first attempt writes half of its output, leaves a marker file `<marker_dir>/<stage>-<mesh>`
and SIGKILLs its process; an attempt that finds the marker logs "retried attempt" and finishes.
"""

import os
import signal
from pathlib import Path

from pydantic import Field

from pipeline import Context, Params, stage


class KillOnceParams(Params):
    marker_dir: str = Field(description="folder for the markers of first attempts")


def kill_first_attempt(ctx: Context[KillOnceParams], name: str) -> None:
    text = ctx.inputs["data"].read_text()
    with ctx.outputs["out"].open("w") as out:
        out.write(text[: len(text) // 2])
        out.flush()
        marker = Path(ctx.params.marker_dir) / f"{name}-{ctx.mesh.id}"
        if not marker.exists():
            marker.write_text(str(os.getpid()))
            ctx.log.info("first attempt in pid %d: killing it", os.getpid())
            os.kill(os.getpid(), signal.SIGKILL)
        ctx.log.info("retried attempt in pid %d (first was pid %s)", os.getpid(),
                     marker.read_text())
        out.write(text[len(text) // 2 :].upper())


@stage(inputs={"data": "source.data"}, outputs={"out": "out.txt"}, params=KillOnceParams)
def killonce(ctx: Context[KillOnceParams]) -> None:
    kill_first_attempt(ctx, "killonce")
