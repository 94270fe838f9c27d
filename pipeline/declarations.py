"""The declaration cache: what the driver needs of each stage module, kept between processes, so
that planning an unchanged DAG imports no stage module (nor pydantic, nor what stages import),
and the parsed DAG files, by their text's digest (nor PyYAML).

For each stage module it keeps the stage's declaration (name, inputs, outputs, scope,
resources, version, warm, the names of its parameters and of its path parameters), its code
fingerprint, and its parameters validated into JSON for each set of values a DAG gave them.
An entry holds while every source file its fingerprint read, and every project folder whose
listing decided where an import comes from, has the (mtime, size, inode) it had; the whole cache
holds while the Python version, the engine's own files and the site-packages folders (any
install or upgrade changes them) are unchanged. An entry whose files or folders changed less
than FRESH_SECONDS before it was made is not kept (a second change within one timestamp tick
would not show), nor one made from a module this process had loaded before the DAG load began
(a long-lived process may hold code older than its files). The file's first line is the digest
of the rest: a missing, unreadable, damaged or malformed cache file or entry is ignored (the
stage module is imported again, the DAG file parsed again).

A stage read from the cache imports its module only when its Python objects are needed: its
parameters model (to run it) or its mesh source's `companions` function (to hash a mesh file's
companions).
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

from .hashing import (
    FRESH_SECONDS,
    CodeFingerprint,
    canonical_json,
    code_fingerprint,
    digest_bytes,
    module_name,
)
from .stage import Input, MeshSource, Resources, Stage, load_stage
from .store import atomic_write

PARAMS_KEPT = 1000  # validated parameter sets kept per stage module (the oldest go first)
DAGS_KEPT = 64  # parsed DAG files kept (the oldest go first)


class InvalidParams(ValueError):
    """Parameter values a stage's model rejects: where (the field path), why, and what came."""

    def __init__(self, loc: tuple[str, ...], message: str, got: str | None):
        super().__init__(message)
        self.loc, self.message, self.got = loc, message, got


@dataclass(frozen=True)
class Companions:
    """The `companions` function of a cached stage's mesh source: imports the stage to call it."""

    module: str
    input: str

    def __call__(self, path: Path) -> list[Path]:
        package, _, name = self.module.rpartition(".")
        return load_stage(package, name).inputs[self.input].companions(path)


@dataclass(frozen=True)
class CachedStage:
    """A stage's declaration as the cache kept it: what planning and keying read. `params` (the
    parameters model) imports the stage module (the live `Stage`) on first use."""

    name: str
    module: str
    inputs: dict[str, Input | MeshSource]
    outputs: dict[str, str]
    scope: str
    resources: Resources
    version: str
    warm: bool
    param_names: tuple[str, ...]
    path_params: tuple[str, ...]

    @cached_property
    def live(self) -> Stage:
        package, _, name = self.module.rpartition(".")
        return load_stage(package, name)

    @property
    def params(self) -> Any:
        return self.live.params


def _sig(path: Path) -> list[int] | None:
    try:
        st = os.stat(path)
    except OSError:
        return None
    return [st.st_mtime_ns, st.st_size, st.st_ino]


def _environment() -> dict[str, Any]:
    """What every entry depends on besides its own files: the interpreter, the engine's source
    files and the installed packages."""
    engine = Path(__file__).parent
    packages = sorted(p for p in sys.path if p.endswith(("site-packages", "dist-packages")))
    return {"python": sys.version,
            "engine": {p.name: _sig(p) for p in sorted(engine.glob("*.py"))},
            "packages": {p: _sig(Path(p)) for p in packages}}


def _declaration(stage: Stage) -> dict[str, Any]:
    inputs: dict[str, dict] = {}
    for name, spec in stage.inputs.items():
        inputs[name] = ({"mesh": True, "companions": spec.companions is not None}
                        if isinstance(spec, MeshSource)
                        else {"source": spec.source, "optional": spec.optional})
    return {"name": stage.name, "inputs": inputs, "outputs": stage.outputs,
            "scope": stage.scope, "resources": [stage.resources.cpus, stage.resources.gpus],
            "version": stage.version, "warm": stage.warm, "params": list(stage.param_names),
            "path_params": list(stage.path_params)}


def _strings(value: Any) -> list[str]:
    if not (isinstance(value, list) and all(isinstance(v, str) for v in value)):
        raise ValueError("expected a list of strings")
    return value


def _cached_stage(module: str, rec: dict[str, Any]) -> CachedStage:
    """The declaration of `_declaration`'s record; ValueError, KeyError or TypeError when the
    record is malformed."""
    inputs: dict[str, Input | MeshSource] = {}
    for name, spec in rec["inputs"].items():
        if spec.get("mesh") is True:
            inputs[name] = MeshSource(Companions(module, name) if spec["companions"] else None)
        else:
            inputs[name] = Input(spec["source"], spec["optional"])
    cpus, gpus = rec["resources"]
    fields = (rec["name"], rec["version"], *rec["outputs"], *rec["outputs"].values())
    if not (all(isinstance(v, str) for v in fields) and rec["scope"] in ("per_mesh", "all_meshes")
            and isinstance(rec["warm"], bool) and type(cpus) is int and type(gpus) is int
            and all(isinstance(i.optional, bool) for i in inputs.values() if isinstance(i, Input))):
        raise ValueError("malformed declaration")
    return CachedStage(rec["name"], module, inputs, dict(rec["outputs"]), rec["scope"],
                       Resources(cpus, gpus), rec["version"], rec["warm"],
                       tuple(_strings(rec["params"])), tuple(_strings(rec["path_params"])))


def _values_key(stage: Stage | CachedStage, values: dict[str, Any]) -> str | None:
    """Canonical JSON of parameter values (paths as text), or None when they are not JSON
    (a YAML date, say): such values are validated every time."""
    plain = {k: str(v) if k in stage.path_params and isinstance(v, Path) else v
             for k, v in values.items()}
    try:
        return canonical_json(plain)
    except (TypeError, ValueError):
        return None


@dataclass
class _Entry:
    """A stage module's entry, checked against its files for this process."""

    raw: dict[str, Any]  # as in the file
    stage: CachedStage
    code: CodeFingerprint


class DeclarationCache:
    """The cache kept in `path` (None: this process only). One object serves one DAG load and
    the runs planned from it: an entry is checked against its files once, when first read."""

    def __init__(self, path: Path | None):
        self.path = path
        self._data: dict[str, Any] | None = None  # the file: {env, modules, dags}
        self._entries: dict[str, _Entry | None] = {}  # checked this process, by module
        self._dirty = False
        # Modules loaded before: their code may predate their files (a long-lived process), so
        # an entry that involves one is used here but not kept.
        self._preloaded = set(sys.modules)

    def _file(self) -> dict[str, Any]:
        if self._data is None:
            self._data = {"env": None, "modules": {}, "dags": {}}
            if self.path is not None:
                env = _environment()
                self._data["env"] = env
                try:  # the first line is the digest of the rest: a damaged file is not trusted
                    check, _, body = self.path.read_text().partition("\n")
                    data = json.loads(body) if digest_bytes(body.encode()) == check else None
                except (OSError, ValueError):
                    return self._data
                if isinstance(data, dict) and data.get("env") == env and all(
                        isinstance(data.get(k), dict) for k in ("modules", "dags")):
                    self._data = data
        return self._data

    def _file_modules(self) -> dict[str, dict]:
        return self._file()["modules"]

    def dag(self, text: str, parse: Callable[[str], Any]) -> Any:
        """`parse(text)` (a DAG file's YAML), kept by the text's digest when JSON gives it back
        exactly (a YAML date or set, or a key that is not text, is parsed every time). Each call
        returns objects of its own: loading a DAG changes them."""
        key = digest_bytes(text.encode())
        dags = self._file()["dags"]
        if isinstance(dags.get(key), str):
            with contextlib.suppress(ValueError):
                return json.loads(dags[key])
        raw = parse(text)
        try:
            kept = json.dumps(raw)
        except (TypeError, ValueError):
            return raw
        if json.loads(kept) == raw:
            dags[key] = kept
            while len(dags) > DAGS_KEPT:
                del dags[next(iter(dags))]
            self._dirty = True
        return raw

    def _entry(self, module: str, root: Path) -> _Entry | None:
        if module not in self._entries:
            self._entries[module] = self._check(self._file_modules().get(module), module, root)
        return self._entries[module]

    @staticmethod
    def _check(raw: Any, module: str, root: Path) -> _Entry | None:
        try:
            if raw["root"] != str(root) or not isinstance(raw["params"], dict):
                return None
            for rel, sig in (*raw["files"].items(), *raw["folders"].items()):
                if _sig(root / rel) != sig:
                    return None
            code = raw["code"]
            if not (isinstance(code["digest"], str) and isinstance(code["modules"], dict)):
                return None
            return _Entry(raw, _cached_stage(module, raw["stage"]),
                          CodeFingerprint(code["digest"], dict(code["modules"]),
                                          tuple(raw["folders"])))
        except (KeyError, TypeError, ValueError, AttributeError):
            return None

    def stage(self, package: str, name: str, root: Path | None) -> Stage | CachedStage:
        """The stage `name` of `package` (under project `root`; None: not found there, so
        imported, which reports why): from the cache, else imported and recorded."""
        module = f"{package}.{name}"
        entry = self._entry(module, root) if root is not None else None
        if entry is not None and entry.stage.name == name:
            return entry.stage
        stage = load_stage(package, name)
        if root is not None:
            self._record(module, root, stage)
        return stage

    def _record(self, module: str, root: Path, stage: Stage) -> None:
        code = code_fingerprint(module, root)
        raw = {"root": str(root), "files": {rel: _sig(root / rel) for rel in code.modules},
               "folders": {rel: _sig(root / rel) for rel in code.folders},
               "code": {"digest": code.digest, "modules": code.modules},
               "stage": _declaration(stage), "params": {}}
        self._entries[module] = _Entry(raw, _cached_stage(module, raw["stage"]), code)
        sigs = [*raw["files"].values(), *raw["folders"].values()]
        settled = time.time_ns() - int(FRESH_SECONDS * 1e9)
        if all(sig is not None and sig[0] < settled for sig in sigs) and \
                not any(module_name(rel) in self._preloaded for rel in code.modules):
            self._file_modules()[module] = raw
            self._dirty = True

    def code(self, module: str, root: Path) -> CodeFingerprint:
        """The code fingerprint of `module`: from its entry, else computed."""
        entry = self._entry(module, root)
        return entry.code if entry is not None else code_fingerprint(module, root)

    def params_json(self, stage: Stage | CachedStage, values: dict[str, Any]) -> dict[str, Any]:
        """`values` validated by the stage's parameters model, as JSON (`model_dump(mode=
        "json")`): from the stage module's entry, else validated (importing the stage) and
        recorded. Raises InvalidParams."""
        entry = self._entries.get(stage.module)
        key = _values_key(stage, values)
        kept = entry.raw["params"] if entry is not None else {}
        if key is not None and isinstance(kept.get(key), dict):
            return dict(kept[key])
        from pydantic import ValidationError

        try:
            dumped = stage.params(**values).model_dump(mode="json")
        except ValidationError as exc:
            err = exc.errors()[0]
            loc = tuple(str(x) for x in err["loc"])
            got = repr(err["input"]) if "input" in err and loc else None
            raise InvalidParams(loc, err["msg"], got) from None
        if entry is not None and key is not None:
            kept[key] = dumped
            while len(kept) > PARAMS_KEPT:
                del kept[next(iter(kept))]
            self._dirty = True
        return dict(dumped)

    def save(self) -> None:
        if not self._dirty or self.path is None:
            return
        body = json.dumps(self._file())
        atomic_write(self.path, f"{digest_bytes(body.encode())}\n{body}")
        self._dirty = False
