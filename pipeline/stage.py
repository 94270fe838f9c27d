"""Declaring a stage: typed parameters, named inputs and outputs, scope, resources.

A stage is a function of a `Context`, declared with the `stage` decorator::

    class Params(pipeline.Params):
        count: int = Field(16, ge=1, description="number of global cameras")

    @stage(
        inputs={"mesh": "prepare_mesh.mesh"},
        outputs={"cameras": "cameras.json", "views": "views/"},
        params=Params,
    )
    def sample_cameras(ctx: Context[Params]) -> None:
        ...

Inputs name the output of another stage instance (`"instance.output"`), optionally
(`Input("train.model", optional=True)`), or the mesh's own source file (`MeshSource()`).
Outputs map a name to the file (or, ending in "/", the folder) the stage writes inside the fresh
directory it is given. A DAG can rewire any input to another instance or another mesh.
"""

from __future__ import annotations

import importlib
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

if TYPE_CHECKING:
    from .params import Params

Scope = Literal["per_mesh", "all_meshes"]


class _PathMarker:
    """Marks a parameter holding a path to a user's file or folder: the key uses its content."""


class _SecretMarker:
    """Marks a parameter holding the *name* of an environment variable with a secret."""


ExternalPath = Annotated[Path, _PathMarker()]
"""A parameter naming a file or folder outside the store (weights, an image folder). Relative
paths are resolved against the DAG file's folder; the cache key uses the content digest."""

SecretEnv = Annotated[str, _SecretMarker()]
"""A parameter naming an environment variable that holds a secret (an API key). Only the name
enters keys, manifests and logs; `ctx.secret(field)` reads the value at run time."""


def _field_has_marker(annotation: Any, marker: type) -> bool:
    if typing.get_origin(annotation) is Annotated:
        return any(isinstance(m, marker) for m in annotation.__metadata__)
    return any(_field_has_marker(a, marker) for a in typing.get_args(annotation))


def path_fields(params: type[Params]) -> list[str]:
    return [n for n, f in params.model_fields.items()
            if _field_has_marker(f.annotation, _PathMarker)
            or any(isinstance(m, _PathMarker) for m in f.metadata)]


def secret_fields(params: type[Params]) -> list[str]:
    return [n for n, f in params.model_fields.items()
            if _field_has_marker(f.annotation, _SecretMarker)
            or any(isinstance(m, _SecretMarker) for m in f.metadata)]


@dataclass(frozen=True)
class Input:
    """An input produced by another stage instance: `source` is "instance.output"."""

    source: str
    optional: bool = False

    def __post_init__(self) -> None:
        if self.source.count(".") != 1 or not all(self.source.split(".")):
            raise ValueError(f"an input source is 'instance.output', got {self.source!r}")


@dataclass(frozen=True)
class MeshSource:
    """The mesh's own source: its file (hashed with the files `companions(path)` names, e.g. an
    OBJ's MTL and textures) or, for a generated mesh, its `generate` spec from the DAG."""

    companions: Callable[[Path], list[Path]] | None = None


@dataclass(frozen=True)
class Resources:
    """What one run of the stage needs from the executor. Thread pools of numpy and torch are
    pinned to `cpus` so results do not depend on the executor."""

    cpus: int = 1
    gpus: int = 0


@dataclass(frozen=True)
class Stage:
    name: str
    fn: Callable[..., None]
    params: type[Params]
    inputs: dict[str, Input | MeshSource]
    outputs: dict[str, str]
    scope: Scope = "per_mesh"
    resources: Resources = field(default_factory=Resources)
    version: str = ""
    module: str = ""
    warm: bool = False

    @property
    def doc(self) -> str:
        return (self.fn.__doc__ or "").strip()

    @property
    def param_names(self) -> tuple[str, ...]:
        return tuple(self.params.model_fields)

    @property
    def path_params(self) -> tuple[str, ...]:
        """The parameters that name a file or folder (`ExternalPath`)."""
        return tuple(path_fields(self.params))

    def output_is_dir(self, name: str) -> bool:
        return self.outputs[name].endswith("/")


def stage(
    *,
    outputs: dict[str, str],
    inputs: dict[str, str | Input | MeshSource] | None = None,
    params: type[Params] | None = None,
    scope: Scope = "per_mesh",
    resources: Resources | None = None,
    version: str = "",
    name: str | None = None,
    warm: bool = False,
) -> Callable[[Callable[..., None]], Stage]:
    """Declare a stage; see the module docstring. `params` defaults to `Params` (no
    parameters); `version` forces invalidation when bumped.

    warm=True marks a stage that loads something big (a model) through `ctx.warm`: executors
    keep it in a long-lived worker (a Ray actor under the Ray executor) across meshes.
    """
    if scope not in ("per_mesh", "all_meshes"):
        raise ValueError(f"scope must be 'per_mesh' or 'all_meshes', got {scope!r}")
    from .params import Params  # pydantic: imported with the stage modules, not by the driver

    params = Params if params is None else params
    if not (isinstance(params, type) and issubclass(params, Params)):
        raise TypeError("params must be a subclass of pipeline.Params")
    parsed = {k: Input(v) if isinstance(v, str) else v for k, v in (inputs or {}).items()}
    for out, filename in outputs.items():
        if not filename or "/" in filename.rstrip("/") or filename in (".", "..", "./"):
            raise ValueError(f"output {out!r}: give a plain file name or 'folder/', "
                             f"got {filename!r}")

    def wrap(fn: Callable[..., None]) -> Stage:
        return Stage(
            name=name or fn.__name__,
            fn=fn,
            params=params,
            inputs=parsed,
            outputs=dict(outputs),
            scope=scope,
            resources=resources or Resources(),
            version=version,
            module=fn.__module__,
            warm=warm,
        )

    return wrap


def load_stage(package: str, name: str) -> Stage:
    """Import `package.name` and return the Stage it declares under that name."""
    module_name = f"{package}.{name}"
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name not in (module_name, package):
            raise
        raise LookupError(f"no stage module {module_name}") from exc
    stages = [v for v in vars(module).values() if isinstance(v, Stage) and v.module == module_name]
    match = [s for s in stages if s.name == name]
    if not match:
        raise LookupError(f"module {module_name} declares no stage named {name!r}")
    return match[0]
