"""gloss-pipeline's workflow engine: declared stages, content-hashed artifacts, a DAG runner.

The engine is generic: it knows stages, meshes as ids with a source, and artifacts; it never
imports the texturing stages (a DAG names the package they live in).
"""

from typing import Any

from .context import Context, MeshEntry, Progress
from .stage import ExternalPath, Input, MeshSource, Resources, SecretEnv, Stage, stage

__all__ = [
    "Context",
    "ExternalPath",
    "Input",
    "MeshEntry",
    "MeshSource",
    "Params",
    "Progress",
    "Resources",
    "SecretEnv",
    "Stage",
    "stage",
]


def __getattr__(name: str) -> Any:
    """`pipeline.Params` imports pydantic when a stage module first asks for it: the driver
    plans a DAG whose stages are in the declaration cache without it."""
    if name == "Params":
        from .params import Params

        return Params
    raise AttributeError(f"module 'pipeline' has no attribute {name!r}")
