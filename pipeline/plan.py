"""From a DAG to runs: nodes (stage instance x mesh), their dependencies, and cache keys.

The cache key of a run is the digest of::

    {schema, stage, version, code, params}   -- the stage part, shared by many runs
    inputs                                   -- content digests of every input
    seed                                     -- from (DAG or instance seed, mesh id, stage)

so equal keys mean equal work: the stored result is restored instead of recomputed, and an
upstream re-run whose output is byte-identical changes no downstream key (early cutoff).

A re-run reuses the keys of the DAG's run record instead of hashing them again. The basis of a
plan is the digest of everything but upstream outputs that enters its keys (the DAG file, the
mesh ids and sources, the stage parts). The end of a run of the whole DAG in which every run got
its outputs stamps every run's record with the basis: then each recorded key was made from its
upstream runs' recorded outputs. Any other save (part of the DAG, a failure, a save during the
run, an older engine) records runs without the stamp. So a run whose record and whose upstream
runs' records carry this plan's basis, and whose upstream runs restored their recorded outputs,
has its recorded key. (A change to how keys are made bumps SCHEMA, which is in every stage part.)
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .context import MeshEntry
from .dag import Dag, Instance, Wire
from .hashing import CodeFingerprint, canonical_json, digest_bytes, digest_json
from .stage import MeshSource
from .store import SCHEMA, Store


@functools.lru_cache(maxsize=1 << 16)  # pure; instances of one stage share their seeds
def derive_seed(dag_seed: int, mesh_id: str, stage_name: str) -> int:
    return int(digest_bytes(f"{dag_seed}:{mesh_id}:{stage_name}".encode())[:15], 16)


@dataclass(eq=False)
class Node:
    """One run of a stage instance: for one mesh, or (mesh None) over all meshes."""

    instance: Instance
    mesh: MeshEntry | None
    deps: dict[str, Any] = field(default_factory=dict)  # input -> Node | {mesh: Node} | None
    id: str = field(init=False)  # "instance@mesh", "instance@*" for a run over all meshes
    key: str | None = None
    inputs: dict[str, Any] | None = None  # the input digests of the key (None while unknown)
    outputs: dict[str, dict] | None = None
    state: str = "pending"  # pending | restored | ran | failed | skipped | not_run
    from_remote: bool = False  # restored from the remote cache, not from the local store
    error: str | None = None
    log: str = ""
    seconds: float = 0.0
    last_seconds: float | None = None  # of its last run in the store (the ETA's first guess)

    def __post_init__(self) -> None:
        self.id = f"{self.instance.name}@{self.mesh_id}"

    @property
    def mesh_id(self) -> str:
        return self.mesh.id if self.mesh else "*"

    def upstream(self) -> list[Node]:
        out: list[Node] = []
        for dep in self.deps.values():
            if isinstance(dep, Node):
                out.append(dep)
            elif isinstance(dep, dict):
                out.extend(dep.values())
        return out

    def __repr__(self) -> str:
        return f"Node({self.id}, {self.state})"


class PlanError(ValueError):
    pass


@dataclass
class Plan:
    dag: Dag
    nodes: list[Node]  # topological order

    def by_id(self) -> dict[str, Node]:
        return {n.id: n for n in self.nodes}


def build_plan(dag: Dag, targets: list[str] | None = None, meshes: list[str] | None = None
               ) -> Plan:
    """All runs of the DAG, or those needed for `targets` (instance names), for `meshes`."""
    for t in targets or []:
        if t not in dag.instances:
            from .dag import suggest

            raise PlanError(f"no stage instance {t!r} in {dag.path.name}; "
                            f"{suggest(t, list(dag.instances))}instances: "
                            f"{', '.join(dag.instances)}")
    for m in meshes or []:
        if m not in dag.mesh_ids:
            from .dag import suggest

            raise PlanError(f"no mesh {m!r} in {dag.path.name}; {suggest(m, dag.mesh_ids)}"
                            f"meshes: {', '.join(dag.mesh_ids[:20])}")
    nodes: dict[str, Node] = {}
    order: list[Node] = []  # each node after its dependencies (depth-first post-order)
    mesh_sets: dict[str, set[str]] = {}  # instance -> the meshes it runs for (fast membership)

    def get(instance: str, mesh_id: str | None) -> Node | None:
        inst = dag.instances[instance]
        if inst.stage.scope == "all_meshes":
            mesh_id = None
        else:
            runs_for = mesh_sets.get(instance)
            if runs_for is None:
                runs_for = mesh_sets[instance] = set(dag.instance_meshes(instance))
            if mesh_id not in runs_for:
                return None
        node_id = f"{instance}@{mesh_id or '*'}"
        if node_id in nodes:
            return nodes[node_id]
        node = Node(inst, dag.mesh(mesh_id) if mesh_id else None)
        nodes[node_id] = node
        for input_name, wire in inst.wiring.items():
            if not isinstance(wire, Wire):
                node.deps[input_name] = wire  # MeshSource or None
                continue
            producer = dag.instances[wire.instance]
            if producer.stage.scope == "all_meshes":
                node.deps[input_name] = get(wire.instance, None)
            elif inst.stage.scope == "all_meshes":
                node.deps[input_name] = {m: get(wire.instance, m)
                                         for m in dag.instance_meshes(wire.instance)}
            else:
                dep = get(wire.instance, wire.mesh or mesh_id)
                if dep is None and not wire.optional:
                    raise PlanError(f"{node_id}: input {input_name!r} needs {wire} for mesh "
                                    f"{wire.mesh or mesh_id!r}, which that instance does not run")
                node.deps[input_name] = dep
        order.append(node)
        return node

    names = targets or list(dag.instances)
    for name in names:
        inst = dag.instances[name]
        if inst.stage.scope == "all_meshes":
            if meshes and not targets:
                continue  # an aggregate needs every mesh; run it without --mesh
            get(name, None)
        else:
            for m in dag.instance_meshes(name):
                if not meshes or m in meshes:
                    get(name, m)
    return Plan(dag, order)


class KeyMaker:
    """Computes cache keys; caches what is shared between runs (code and parameter digests)."""

    def __init__(self, dag: Dag, store: Store):
        self.dag, self.store = dag, store
        self.recorded: dict[str, dict] | None = None  # the DAG's run record, by node id
        self.stamp: str | None = None  # this plan's basis (16 hex digits) as records carry it
        self._code: dict[str, CodeFingerprint] = {}
        self._static: dict[tuple[str, str], tuple[str, dict]] = {}
        self._sources: dict[str, str] = {}

    def code(self, module: str) -> CodeFingerprint:
        if module not in self._code:
            self._code[module] = self.dag.declarations.code(module, self.dag.project_root)
        return self._code[module]

    def params_json(self, inst: Instance, mesh_id: str | None) -> dict:
        values = self.dag.params_json(inst.name, mesh_id)
        for name in inst.stage.path_params:
            if values.get(name) is not None:
                values[name] = {"digest": self.store.stat_cache.digest(Path(values[name]))}
        return values

    def static(self, node: Node) -> tuple[str, dict]:
        return self._static_of(node.instance, node.mesh.id if node.mesh else None)

    def _static_of(self, inst: Instance, mesh_id: str | None) -> tuple[str, dict]:
        overrides = self.dag.mesh_params.get(mesh_id) if mesh_id else None
        cache_key = (inst.name, mesh_id if overrides and inst.name in overrides else "")
        if cache_key not in self._static:
            stage = inst.stage
            fields = {"schema": SCHEMA, "stage": stage.name, "version": stage.version,
                      "code": self.code(stage.module).digest,
                      "params": self.params_json(inst, cache_key[1] or None)}
            self._static[cache_key] = (canonical_json(fields), fields)
        return self._static[cache_key]

    def source_digest(self, mesh: MeshEntry, spec: MeshSource) -> str:
        if mesh.id not in self._sources:
            if mesh.path is None:
                self._sources[mesh.id] = digest_json({"generate": mesh.generate})
            else:
                companions = spec.companions(mesh.path) if spec.companions else []
                files = {p.name: self.store.stat_cache.digest(p) for p in companions
                         if Path(p).exists()}
                self._sources[mesh.id] = digest_json(
                    {"file": self.store.stat_cache.digest(mesh.path), "companions": files})
        return self._sources[mesh.id]

    def input_digests(self, node: Node) -> dict[str, Any] | None:
        """Digests of the node's inputs, or None while an upstream result is unknown."""
        out: dict[str, Any] = {}
        wiring = node.instance.wiring
        for name, dep in node.deps.items():
            if isinstance(dep, Node):
                if dep.outputs is None:
                    return None
                out[name] = dep.outputs[wiring[name].output]["digest"]  # type: ignore[union-attr]
            elif dep is None:
                out[name] = None
            elif isinstance(dep, MeshSource):
                if node.mesh is None:
                    raise PlanError(f"{node.id}: a MeshSource input needs a per-mesh stage")
                out[name] = self.source_digest(node.mesh, dep)
            else:
                digests = {}
                output = wiring[name].output  # type: ignore[union-attr]
                for m, n in dep.items():
                    if n.outputs is None:
                        return None
                    digests[m] = n.outputs[output]["digest"]
                out[name] = digests
        return out

    def basis(self) -> str:
        """The digest of what enters the DAG's keys besides upstream runs' outputs: the DAG file
        (wiring, seed, instances), the mesh ids and sources, the stage parts of every instance
        (with each mesh's parameter overrides)."""
        statics: dict[str, str] = {}  # "instance@mesh" (mesh "" where no override): stage part
        sources: dict[str, str] = {}
        for name, inst in self.dag.instances.items():
            variants = [m for m, per in self.dag.mesh_params.items() if name in per]
            for m in [None, *variants]:
                statics[f"{name}@{m or ''}"] = self._static_of(inst, m)[0]
            for spec in inst.wiring.values():
                if isinstance(spec, MeshSource) and inst.stage.scope == "per_mesh":
                    for m in self.dag.instance_meshes(name):
                        sources[m] = self.source_digest(self.dag.mesh(m), spec)
        return digest_json({"dag": self.store.stat_cache.digest(self.dag.path),
                            "meshes": self.dag.mesh_ids, "sources": sources,
                            "statics": statics})

    def _stamped(self, node: Node) -> dict | None:
        """The node's run record when it carries this plan's basis (see the module docstring)."""
        record = self.recorded.get(node.id) if self.recorded is not None else None
        return record if record is not None and record.get("basis") == self.stamp else None

    def key(self, node: Node) -> bool:
        """Fill node.key and node.inputs; False while an upstream result is unknown."""
        record = self._stamped(node)
        if record is not None and all((r := self._stamped(d)) is not None
                                      and d.outputs is r["outputs"] for d in node.upstream()):
            node.key, node.inputs = record["key"], None
            return True
        inputs = self.input_digests(node)
        if inputs is None:
            return False
        seed = self.seed(node)
        node.key = digest_bytes(
            f"{self.static(node)[0]}|{canonical_json(inputs)}|{seed}".encode())
        node.inputs = inputs
        return True

    def seed(self, node: Node) -> int:
        """The run's seed: from the instance's seed (else the DAG's), the mesh and the stage,
        so instances of one stage share their seeds unless one is given its own."""
        return derive_seed(self.dag.seed_of(node.instance.name), node.mesh_id,
                           node.instance.stage.name)

    def fields(self, node: Node) -> dict[str, Any]:
        """The fields of a keyed node's key, as its manifest records them."""
        inputs = node.inputs if node.inputs is not None else self.input_digests(node)
        return {**self.static(node)[1], "inputs": inputs, "seed": self.seed(node)}


def input_paths(store: Store, node: Node) -> tuple[dict[str, Any], dict[str, Any]]:
    """(paths the stage reads, manifest entries {source, digests}) of a node's inputs."""
    paths: dict[str, Any] = {}
    entries: dict[str, Any] = {}
    for name, dep in node.deps.items():
        wire = node.instance.wiring[name]
        if dep is None:
            paths[name] = None
            entries[name] = None
        elif isinstance(dep, MeshSource):
            assert node.mesh is not None
            paths[name] = node.mesh.path
            entries[name] = {"source": "mesh", "path": str(node.mesh.path or ""),
                             "generate": node.mesh.generate}
        elif isinstance(dep, Node):
            record = dep.outputs[wire.output]
            paths[name] = store.output_path(record)
            entries[name] = {"source": f"{dep.id}.{wire.output}",
                             "digests": {dep.mesh_id: record["digest"]},
                             "keys": {dep.mesh_id: dep.key}}
        else:
            recs = {m: n.outputs[wire.output] for m, n in dep.items()}
            paths[name] = {m: store.output_path(r) for m, r in recs.items()}
            entries[name] = {"source": f"{wire.instance}.{wire.output}@*",
                             "digests": {m: r["digest"] for m, r in recs.items()},
                             "keys": {m: n.key for m, n in dep.items()}}
    return paths, entries
