"""DAG files: loading and validating a YAML pipeline definition.

```yaml
name: smoke                 # names the run records and the views folder
seed: 0                     # the DAG seed; every run's seed derives from (seed, mesh id, stage)
stages_package: stages      # where stage modules live (default: stages)
keep_going: false           # go on with other meshes after a failure (default: false)
meshes:
  - id: urchin              # a generated mesh: `generate` is passed to the stage reading it
    generate: {shape: urchin, seed: 1}
  - path: meshes/spot.obj   # id defaults to the file stem; paths are relative to this file
    params: {sample_cameras: {count: 32}}     # per-mesh parameter overrides
  - glob: "meshes/*.obj"    # one mesh per match
stages:
  prepare_mesh: {}
  sample_cameras: {params: {count: 16}}
  train_no_geometry:        # a second instance of a stage, with its own parameters
    stage: train
    params: {geometry: false}
  complete_transfer:
    stage: complete
    inputs: {model: {from: train.model, mesh: spot}}    # another mesh's artifact
    meshes: [fish]          # run this instance for some meshes only
  train_seed1:              # a replicate: its own seed in place of the DAG's (other
    stage: train            # instances of a stage otherwise share their seeds)
    seed: 1
```

Every problem is reported as one line naming the file, the line, the key and the fix.
"""

from __future__ import annotations

import contextlib
import difflib
import glob as globlib
import graphlib
import importlib
import importlib.util
import pkgutil
import re
import sys
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .context import MeshEntry
from .declarations import CachedStage, DeclarationCache, InvalidParams
from .stage import Input, MeshSource, Stage, load_stage

if TYPE_CHECKING:
    from .params import Params

__all__ = ["Dag", "DagError", "Instance", "Wire", "available_stages", "load_dag", "load_stage"]

ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
TOP_KEYS = ("name", "seed", "stages_package", "keep_going", "meshes", "stages")
MESH_KEYS = ("id", "path", "glob", "generate", "params")
INSTANCE_KEYS = ("stage", "params", "inputs", "meshes", "seed")


class DagError(ValueError):
    """A DAG file problem; the message is one line: 'file:line: key: problem; fix'."""


def suggest(word: str, options: list[str] | tuple[str, ...]) -> str:
    close = difflib.get_close_matches(word, list(options), n=1, cutoff=0.6)
    return f"did you mean {close[0]!r}? " if close else ""


@dataclass(frozen=True)
class Wire:
    """Where an input comes from: instance.output, for the same mesh or for `mesh`."""

    instance: str
    output: str
    mesh: str | None = None
    optional: bool = False

    def __str__(self) -> str:
        return f"{self.instance}.{self.output}" + (f"@{self.mesh}" if self.mesh else "")


@dataclass
class Instance:
    name: str
    stage: Stage | CachedStage
    params: dict[str, Any]
    wiring: dict[str, Wire | MeshSource | None]
    meshes: list[str] | None = None
    seed: int | None = None  # None: the DAG's


@dataclass
class Dag:
    name: str
    path: Path
    seed: int
    stages_package: str
    keep_going: bool
    meshes: list[MeshEntry]
    instances: dict[str, Instance]
    mesh_params: dict[str, dict[str, dict[str, Any]]]
    project_root: Path
    _params_cache: dict[tuple[str, str], Params] = field(default_factory=dict, repr=False)
    declarations: DeclarationCache = field(default_factory=lambda: DeclarationCache(None),
                                           repr=False)

    def __post_init__(self) -> None:
        self._by_id = {m.id: m for m in self.meshes}
        self.mesh_ids = list(self._by_id)

    def mesh(self, mesh_id: str) -> MeshEntry:
        return self._by_id[mesh_id]

    def seed_of(self, name: str) -> int:
        """The seed an instance's run seeds derive from: its own, else the DAG's."""
        own = self.instances[name].seed
        return self.seed if own is None else own

    def instance_meshes(self, name: str) -> list[str]:
        inst = self.instances[name]
        return inst.meshes if inst.meshes is not None else self.mesh_ids

    def _values(self, instance: str, mesh_id: str | None) -> dict[str, Any]:
        override = self.mesh_params.get(mesh_id or "", {}).get(instance)
        return {**self.instances[instance].params, **(override or {})}

    def params_for(self, instance: str, mesh_id: str | None) -> Params:
        """Validated parameters of an instance for one mesh (per-mesh overrides applied); a
        stage read from the declaration cache is imported for them."""
        override = self.mesh_params.get(mesh_id or "", {}).get(instance)
        cache_key = (instance, mesh_id if override else "")
        if cache_key not in self._params_cache:
            values = self._values(instance, mesh_id)
            self._params_cache[cache_key] = self.instances[instance].stage.params(**values)
        return self._params_cache[cache_key]

    def params_json(self, instance: str, mesh_id: str | None) -> dict[str, Any]:
        """The same parameters as JSON (`model_dump(mode="json")`), from the declaration cache
        when it holds them."""
        return self.declarations.params_json(self.instances[instance].stage,
                                             self._values(instance, mesh_id))


class _Lines:
    """Line numbers of keys in the YAML file, for error messages (read at the first error)."""

    def __init__(self, text: str, file: str):
        self.file, self.text = file, text

    @cached_property
    def lines(self) -> dict[tuple, int]:
        import yaml  # a DAG the declaration cache has seen is loaded without PyYAML

        self._lines: dict[tuple, int] = {}
        with contextlib.suppress(yaml.YAMLError):
            self._walk(yaml.compose(self.text), ())
        return self._lines

    def _walk(self, node: Any, path: tuple) -> None:
        import yaml

        self._lines.setdefault(path, node.start_mark.line + 1)
        if isinstance(node, yaml.MappingNode):
            for k, v in node.value:
                self._lines[(*path, k.value)] = k.start_mark.line + 1
                self._walk(v, (*path, k.value))
        elif isinstance(node, yaml.SequenceNode):
            for i, v in enumerate(node.value):
                self._walk(v, (*path, i))

    def error(self, path: tuple, message: str) -> DagError:
        line = None
        for n in range(len(path), -1, -1):
            if path[:n] in self.lines:
                line = self.lines[path[:n]]
                break
        where = ".".join(f"[{p}]" if isinstance(p, int) else str(p) for p in path)
        where = where.replace(".[", "[")
        loc = f"{self.file}:{line}" if line else self.file
        return DagError(f"{loc}: {where}: {message}" if where else f"{loc}: {message}")


def _check_keys(lines: _Lines, path: tuple, mapping: dict, allowed: tuple, what: str) -> None:
    for key in mapping:
        if key not in allowed:
            raise lines.error((*path, key), f"unknown key in {what}; {suggest(str(key), allowed)}"
                              f"allowed keys: {', '.join(allowed)}")


def available_stages(package: str) -> list[str]:
    """The modules of `package` that declare a stage of their own name (its sub-packages and
    helper modules are not stages)."""
    try:
        pkg = importlib.import_module(package)
    except ModuleNotFoundError:
        return []
    names = []
    for m in pkgutil.iter_modules(pkg.__path__):
        if m.ispkg or m.name.startswith("_"):
            continue
        try:
            load_stage(package, m.name)
        except LookupError:
            continue
        names.append(m.name)
    return sorted(names)


def project_root(package: str) -> Path | None:
    """The folder holding `package`'s top-level package, found without importing it (None:
    not found; importing the stage then says why)."""
    spec = importlib.util.find_spec(package.split(".")[0])
    if spec is None or spec.origin is None:
        return None
    return Path(spec.origin).resolve().parent.parent


def _make_importable(package: str, start: Path) -> None:
    """Let `package` be imported from the nearest folder above the DAG file that holds it,
    when it is not installed."""
    top = package.split(".")[0]
    if importlib.util.find_spec(top) is not None:
        return
    for folder in (start, *start.parents):
        if (folder / top / "__init__.py").is_file():
            sys.path.insert(0, str(folder))
            return


def load_dag(path: Path | str, cache: Path | None = None) -> Dag:
    """Load and validate a DAG file. `cache`: the declaration cache file (`declarations.py`;
    `Store.declarations_path`), so that unchanged stage modules are not imported and an
    unchanged DAG file is not parsed again; None: this process only. Runs save it
    (`Runner.run`)."""
    path = Path(path).resolve()
    file = str(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise DagError(f"{file}: DAG file not found; give the path of a YAML file such as "
                       f"dags/smoke.yaml") from None
    declarations = DeclarationCache(cache)
    raw = declarations.dag(text, lambda t: _parse_yaml(t, file))
    lines = _Lines(text, file)
    if not isinstance(raw, dict):
        raise lines.error((), "a DAG file is a mapping with keys name, meshes, stages")
    _check_keys(lines, (), raw, TOP_KEYS, "a DAG file")
    for key in ("name", "meshes", "stages"):
        if key not in raw:
            raise lines.error((), f"missing required key {key!r}")
    name = raw["name"]
    if not isinstance(name, str) or not ID_RE.match(name):
        raise lines.error(("name",), f"DAG name must be a word of letters, digits, '_', '-', '.';"
                          f" got {name!r}")
    seed = raw.get("seed", 0)
    if not isinstance(seed, int) or isinstance(seed, bool):
        raise lines.error(("seed",), f"seed must be an integer, got {seed!r}")
    keep_going = raw.get("keep_going", False)
    if not isinstance(keep_going, bool):
        raise lines.error(("keep_going",), f"keep_going must be true or false, got {keep_going!r}")
    package = raw.get("stages_package", "stages")
    if not isinstance(package, str) or not re.match(r"^[A-Za-z_][\w.]*$", package):
        raise lines.error(("stages_package",), f"a Python package name, got {package!r}")
    _make_importable(package, path.parent)
    root = project_root(package)
    if root is None and importlib.util.find_spec(package.split(".")[0]) is not None:
        raise lines.error(("stages_package",), f"{package.split('.')[0]} is a namespace "
                          "package; give it an __init__.py (its folder's parent is the project "
                          "root, where code fingerprints are taken)")

    meshes, mesh_params = _load_meshes(lines, raw["meshes"], path.parent)
    instances = _load_instances(lines, raw["stages"], package, [m.id for m in meshes],
                                declarations, root)
    for mesh_id, per in mesh_params.items():
        for inst_name in per:
            if inst_name not in instances:
                idx = next(i for i, m in enumerate(meshes) if m.id == mesh_id)
                raise lines.error(("meshes", idx, "params", inst_name),
                                  f"no stage instance {inst_name!r} in this DAG; "
                                  f"{suggest(inst_name, list(instances))}")
    dag = Dag(name=name, path=path, seed=seed, stages_package=package, keep_going=keep_going,
              meshes=meshes, instances=instances, mesh_params=mesh_params,
              project_root=root, declarations=declarations)
    _validate_params(lines, dag)
    _validate_wiring(lines, dag)
    return dag


def _parse_yaml(text: str, file: str) -> Any:
    import yaml  # only for a DAG file the declaration cache has not seen

    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = f":{mark.line + 1}" if mark else ""
        raise DagError(f"{file}{line}: not valid YAML: {getattr(exc, 'problem', exc)}") from None


def _load_meshes(lines: _Lines, raw: Any, base: Path) -> tuple[list[MeshEntry], dict]:
    if not isinstance(raw, list) or not raw:
        raise lines.error(("meshes",), "meshes must be a non-empty list of {id, path | glob | "
                          "generate} entries")
    meshes: list[MeshEntry] = []
    seen: set[str] = set()
    params: dict[str, dict] = {}
    for i, entry in enumerate(raw):
        where = ("meshes", i)
        if isinstance(entry, str):
            entry = {"path": entry}
        if not isinstance(entry, dict):
            raise lines.error(where, "a mesh entry is a path or a mapping with id and path, "
                              "glob or generate")
        _check_keys(lines, where, entry, MESH_KEYS, "a mesh entry")
        sources = [k for k in ("path", "glob", "generate") if k in entry]
        if len(sources) != 1:
            raise lines.error(where, "give exactly one of path, glob or generate")
        overrides = entry.get("params") or {}
        if not isinstance(overrides, dict) or not all(isinstance(v, dict) for v in
                                                      overrides.values()):
            raise lines.error((*where, "params"), "per-mesh params map a stage instance to "
                              "{parameter: value}")
        found: list[MeshEntry] = []
        if "glob" in entry:
            pattern = str(base / entry["glob"])
            matches = sorted(globlib.glob(pattern, recursive=True))
            if not matches:
                raise lines.error((*where, "glob"), f"pattern {pattern} matched no files; "
                                  "globs are relative to the DAG file")
            if "id" in entry:
                raise lines.error((*where, "id"), "a glob entry takes its ids from file names; "
                                  "remove id")
            found = [MeshEntry(id=Path(m).stem, path=Path(m)) for m in matches]
        elif "path" in entry:
            p = (base / str(entry["path"])).resolve()
            if not p.is_file():
                raise lines.error((*where, "path"), f"mesh file not found: {p} (paths are "
                                  "relative to the DAG file)")
            found = [MeshEntry(id=str(entry.get("id", p.stem)), path=p)]
        else:
            if "id" not in entry:
                raise lines.error(where, "a generated mesh needs an id")
            if not isinstance(entry["generate"], dict):
                raise lines.error((*where, "generate"), "generate is a mapping of settings "
                                  "for the stage that makes the mesh")
            found = [MeshEntry(id=str(entry["id"]), generate=dict(entry["generate"]))]
        for mesh in found:
            if not ID_RE.match(mesh.id):
                raise lines.error(where, f"mesh id {mesh.id!r} must be letters, digits, '_', "
                                  "'-', '.'")
            if mesh.id in seen:
                raise lines.error(where, f"duplicate mesh id {mesh.id!r}; give each entry a "
                                  "distinct id")
            seen.add(mesh.id)
            meshes.append(mesh)
            if overrides:
                params[mesh.id] = overrides
    return meshes, params


def _load_instances(lines: _Lines, raw: Any, package: str, mesh_ids: list[str],
                    declarations: DeclarationCache, root: Path | None) -> dict[str, Instance]:
    if not isinstance(raw, dict) or not raw:
        raise lines.error(("stages",), "stages must be a mapping of instance name to "
                          "{stage, params, inputs, meshes, seed}")
    instances: dict[str, Instance] = {}
    for name, entry in raw.items():
        where = ("stages", name)
        entry = entry or {}
        if not isinstance(entry, dict):
            raise lines.error(where, "a stage entry is a mapping (or empty)")
        _check_keys(lines, where, entry, INSTANCE_KEYS, f"stage entry {name!r}")
        if not ID_RE.match(str(name)) or "." in str(name) or "@" in str(name):
            raise lines.error(where, "instance names are letters, digits, '_' and '-'")
        stage_name = entry.get("stage", name)
        try:
            stage = declarations.stage(package, stage_name, root)
        except LookupError as exc:
            options = available_stages(package)
            raise lines.error((*where, "stage") if "stage" in entry else where,
                              f"{exc}; {suggest(stage_name, options)}"
                              f"available stages: {', '.join(options) or '(none)'}") from None
        params = entry.get("params") or {}
        if not isinstance(params, dict):
            raise lines.error((*where, "params"), "params is a mapping of parameter: value")
        wiring: dict[str, Wire | MeshSource | None] = {}
        for input_name, spec in stage.inputs.items():
            wiring[input_name] = spec if isinstance(spec, MeshSource) else _wire(spec)
        raw_inputs = entry.get("inputs") or {}
        if not isinstance(raw_inputs, dict):
            raise lines.error((*where, "inputs"), "inputs map an input name to "
                              "'instance.output' or {from: instance.output, mesh: id}")
        for input_name, value in raw_inputs.items():
            iw = (*where, "inputs", input_name)
            if input_name not in stage.inputs:
                raise lines.error(iw, f"stage {stage_name!r} has no input {input_name!r}; "
                                  f"{suggest(input_name, list(stage.inputs))}"
                                  f"inputs: {', '.join(stage.inputs) or '(none)'}")
            declared = stage.inputs[input_name]
            optional = isinstance(declared, Input) and declared.optional
            if value is None:
                if not optional:
                    raise lines.error(iw, "only an optional input can be switched off with null")
                wiring[input_name] = None
                continue
            mesh = None
            if isinstance(value, dict):
                bad = set(value) - {"from", "mesh"}
                if bad or "from" not in value:
                    raise lines.error(iw, "write {from: instance.output, mesh: id}")
                value, mesh = value["from"], value.get("mesh")
                if mesh is not None and str(mesh) not in mesh_ids:
                    raise lines.error((*iw, "mesh"), f"no mesh {mesh!r} in this DAG; "
                                      f"{suggest(str(mesh), mesh_ids)}")
            if not isinstance(value, str) or value.count(".") != 1:
                raise lines.error(iw, f"an input source is 'instance.output', got {value!r}")
            inst, out = value.split(".")
            wiring[input_name] = Wire(inst, out, str(mesh) if mesh else None, optional)
        meshes = entry.get("meshes")
        if meshes is not None:
            if not isinstance(meshes, list) or not meshes:
                raise lines.error((*where, "meshes"), "meshes is a non-empty list of mesh ids")
            for m in meshes:
                if str(m) not in mesh_ids:
                    raise lines.error((*where, "meshes"), f"no mesh {m!r} in this DAG; "
                                      f"{suggest(str(m), mesh_ids)}")
            meshes = [str(m) for m in meshes]
        seed = entry.get("seed")
        if seed is not None and (not isinstance(seed, int) or isinstance(seed, bool)):
            raise lines.error((*where, "seed"), f"an instance's seed is an integer (it replaces "
                              f"the DAG's seed for this instance), got {seed!r}")
        instances[name] = Instance(name, stage, params, wiring, meshes, seed)
    return instances


def _wire(spec: Input) -> Wire:
    inst, out = spec.source.split(".")
    return Wire(inst, out, None, spec.optional)


def _validate_params(lines: _Lines, dag: Dag) -> None:
    def check(where: tuple, inst: Instance, values: dict) -> None:
        fields = list(inst.stage.param_names)
        for key in values:
            if key not in fields:
                raise lines.error((*where, key), f"unknown parameter of stage "
                                  f"{inst.stage.name!r}; {suggest(key, fields)}"
                                  f"parameters: {', '.join(fields) or '(none)'}")
        for key in inst.stage.path_params:
            if values.get(key) is not None:
                p = Path(str(values[key]))
                p = p if p.is_absolute() else (dag.path.parent / p).resolve()
                if not p.exists():
                    raise lines.error((*where, key), f"file or folder not found: {p} "
                                      "(paths are relative to the DAG file)")
                values[key] = p
        try:
            dag.declarations.params_json(inst.stage, values)
        except InvalidParams as exc:
            got = f" (got {exc.got})" if exc.got is not None else ""
            raise lines.error((*where, *exc.loc), f"{exc.message}{got}") from None

    for name, inst in dag.instances.items():
        check(("stages", name, "params"), inst, inst.params)
    for idx, mesh in enumerate(dag.meshes):
        for inst_name, values in dag.mesh_params.get(mesh.id, {}).items():
            inst = dag.instances[inst_name]
            merged = dict(values)
            check(("meshes", idx, "params", inst_name), inst, merged)
            values.update(merged)


def _validate_wiring(lines: _Lines, dag: Dag) -> None:
    graph: dict[str, set[str]] = {}
    wires: dict[tuple[str, str], list[tuple]] = {}  # (consumer, producer): the inputs wiring it
    for name, inst in dag.instances.items():
        graph[name] = set()
        for input_name, wire in inst.wiring.items():
            if not isinstance(wire, Wire):
                continue
            where = ("stages", name, "inputs", input_name)
            if wire.instance not in dag.instances:
                if wire.optional:
                    inst.wiring[input_name] = None
                    continue
                raise lines.error(
                    where if where[:3] in lines.lines else ("stages", name),
                    f"input {input_name!r} of stage {inst.stage.name!r} needs {wire}, but the "
                    f"DAG has no stage instance {wire.instance!r}; add a {wire.instance!r} "
                    f"entry or wire it, e.g. inputs: {{{input_name}: other.{wire.output}}}; "
                    f"{suggest(wire.instance, list(dag.instances))}".rstrip("; "))
            producer = dag.instances[wire.instance]
            if wire.output not in producer.stage.outputs:
                outs = list(producer.stage.outputs)
                raise lines.error(where, f"stage {producer.stage.name!r} has no output "
                                  f"{wire.output!r}; {suggest(wire.output, outs)}"
                                  f"outputs: {', '.join(outs)}")
            if wire.mesh and producer.stage.scope == "all_meshes":
                raise lines.error(where, f"{wire.instance!r} runs once over all meshes; "
                                  "drop 'mesh:' from this input")
            if producer.stage.scope == "per_mesh" and inst.stage.scope == "per_mesh" \
                    and producer.meshes is not None and not wire.optional:
                missing = [m for m in ([wire.mesh] if wire.mesh else dag.instance_meshes(name))
                           if m not in producer.meshes]
                if missing:
                    raise lines.error(where, f"{wire.instance!r} runs only for meshes "
                                      f"{producer.meshes}, but {name!r} needs it for "
                                      f"{missing}; restrict {name!r} with meshes: too")
            graph[name].add(wire.instance)
            wires.setdefault((name, wire.instance), []).append(where)
    try:
        tuple(graphlib.TopologicalSorter(graph).static_order())
    except graphlib.CycleError as exc:
        nodes = exc.args[1]  # [a, b, ..., a]: each one feeds the next
        cycle = " -> ".join(nodes)
        edges = [(nodes[i + 1], nodes[i]) for i in range(len(nodes) - 1)]
        wired = [w for e in edges for w in wires.get(e, []) if w in lines.lines]  # in the file
        if wired:
            raise lines.error(wired[0], f"this input closes a cycle of stages: {cycle} "
                              "(each feeds the next); wire it to another instance's "
                              "output") from None
        raise lines.error(("stages",), f"stages form a cycle: {cycle} (each feeds the next); "
                          "remove one of these inputs") from None
