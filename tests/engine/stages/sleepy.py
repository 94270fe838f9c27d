"""Copy the upstream text after sleeping `seconds` (to make concurrent drivers overlap)."""

import time

from pydantic import Field

from pipeline import Context, Params, stage


class SleepyParams(Params):
    seconds: float = Field(0.5, ge=0, description="sleep before writing")


@stage(inputs={"data": "source.data"}, outputs={"out": "out.txt"}, params=SleepyParams)
def sleepy(ctx: Context[SleepyParams]) -> None:
    time.sleep(ctx.params.seconds)
    ctx.outputs["out"].write_text(ctx.inputs["data"].read_text())
