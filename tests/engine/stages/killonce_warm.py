"""`killonce` as a warm stage: under Ray it runs in an actor, which is restarted and retried."""

from pipeline import Context, stage
from tests.engine.stages.killonce import KillOnceParams, kill_first_attempt


@stage(inputs={"data": "source.data"}, outputs={"out": "out.txt"}, params=KillOnceParams,
       warm=True)
def killonce_warm(ctx: Context[KillOnceParams]) -> None:
    kill_first_attempt(ctx, "killonce_warm")
