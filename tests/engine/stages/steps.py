"""A long stage that checkpoints into its scratch folder and can be killed mid-run.

Test-only: the environment variable GLOSS_TEST_KILL_AT=k kills the process (os._exit) when step
k is reached, GLOSS_TEST_SLEEP adds a delay per step. A resumed run starts from the checkpoint.
"""

import json
import os
import time

from pydantic import Field

from pipeline import Context, Params, stage


class StepsParams(Params):
    steps: int = Field(10, ge=1)


@stage(inputs={"data": "source.data"}, outputs={"result": "result.json"}, params=StepsParams)
def steps(ctx: Context[StepsParams]) -> None:
    ckpt = ctx.scratch / "ckpt.json"
    state = json.loads(ckpt.read_text()) if ckpt.exists() else {"step": 0, "total": 0}
    ctx.log.info("starting at step %d", state["step"])
    kill_at = int(os.environ.get("GLOSS_TEST_KILL_AT", "-1"))
    progress = ctx.progress(ctx.params.steps, "steps")
    for step in range(state["step"], ctx.params.steps):
        if step == kill_at:
            os._exit(9)
        time.sleep(float(os.environ.get("GLOSS_TEST_SLEEP", "0")))
        state = {"step": step + 1, "total": state["total"] + step * step}
        ckpt.write_text(json.dumps(state))
        progress.advance(loss=1.0 / (step + 1))
    ctx.outputs["result"].write_text(json.dumps({"total": state["total"]}))
