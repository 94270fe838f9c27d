"""gloss-pipeline's workflow engine: declared stages, content-hashed artifacts, a DAG runner.

The engine is generic: it knows stages, meshes as ids with a source, and artifacts; it never
imports the texturing stages (a DAG names the package they live in).
"""

from .context import Context, MeshEntry, Progress
from .stage import ExternalPath, Input, MeshSource, Params, Resources, SecretEnv, Stage, stage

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
