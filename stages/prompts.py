"""Appearance prompts for the mesh's subject: what the generated single views should look like.

Default: templated prompts (colour, material, surface detail, wear), seeded. Optional: an
OpenAI-compatible chat endpoint asked with the paper's system and user prompts (appendix A); its
key is read from the environment variable the `api_key_env` parameter names, and never stored.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from pipeline import Context, Params, SecretEnv, stage


class PromptsParams(Params):
    subject: str = Field("object", min_length=1,
                         description="short description of the mesh, e.g. 'sea urchin shell'")
    count: int = Field(16, ge=1, le=20000, description="number of prompts (paper: ~500)")
    backend: Literal["template", "llm"] = Field("template", description="prompt source")
    base_url: str = Field("https://api.openai.com/v1", description="llm: endpoint root")
    model: str = Field("gpt-4o-mini", description="llm: model name the endpoint serves")
    api_key_env: SecretEnv = Field("OPENAI_API_KEY",
                                   description="llm: environment variable holding the API key")


@stage(outputs={"prompts": "prompts.json"}, params=PromptsParams)
def prompts(ctx: Context[PromptsParams]) -> None:
    from stages.io.artifacts import write_json
    from stages.views.prompts import llm_prompts, template_prompts

    p = ctx.params
    if p.backend == "template":
        lines = template_prompts(p.subject, p.count, ctx.rng)
    else:
        lines = llm_prompts(p.subject, p.count, base_url=p.base_url, model=p.model,
                            api_key=ctx.secret("api_key_env"))
    write_json(ctx.outputs["prompts"], {"subject": p.subject, "backend": p.backend,
                                        "prompts": lines})
    ctx.log.info("%d prompts, e.g. %r", len(lines), lines[0])
