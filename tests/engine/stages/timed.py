"""Record when the run ran and with how many threads, then copy the upstream text.

Test-only: appends one JSON line {mesh, start, end, cpus, omp_threads, omp_wait_policy} to the
file `record` names, so a test sees the runs of several gloss processes side by side.
"""

import json
import os
import time

from pydantic import Field

from pipeline import Context, Params, Resources, stage


class TimedParams(Params):
    record: str = Field(description="file this run appends its record to")
    seconds: float = Field(0.3, ge=0, description="how long the run takes")


@stage(inputs={"data": "source.data"}, outputs={"out": "out.txt"}, params=TimedParams,
       resources=Resources(cpus=2))
def timed(ctx: Context[TimedParams]) -> None:
    start = time.time()
    time.sleep(ctx.params.seconds)
    record = {"mesh": ctx.mesh.id, "start": start, "end": time.time(), "cpus": ctx.cpus,
              "omp_threads": os.environ.get("OMP_NUM_THREADS"),
              "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY")}
    with open(ctx.params.record, "a") as f:
        f.write(json.dumps(record) + "\n")
    ctx.outputs["out"].write_text(ctx.inputs["data"].read_text())
