"""Reads a secret through the context and logs a message containing it."""

from pydantic import Field

from pipeline import Context, Params, SecretEnv, stage


class SecretParams(Params):
    api_key_env: SecretEnv = Field("GLOSS_TEST_KEY", description="env var with the key")


@stage(inputs={"data": "source.data"}, outputs={"out": "out.txt"}, params=SecretParams)
def secretive(ctx: Context[SecretParams]) -> None:
    key = ctx.secret("api_key_env")
    ctx.log.info("calling the service with key %s", key)
    ctx.outputs["out"].write_text(str(len(key)))
