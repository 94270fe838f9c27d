"""The base class of stage parameters, a pydantic model.

Only stage modules (and running a stage) import it: the driver plans an unchanged DAG from the
declaration cache (`declarations.py`), without pydantic.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class Params(BaseModel):
    """Base class of stage parameters: unknown fields are rejected, values are frozen."""

    model_config = ConfigDict(extra="forbid", frozen=True)
