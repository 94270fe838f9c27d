"""The driver: decides what is cached, submits the rest to an executor, records the results.

Scheduling is topological (graphlib) and dynamic: a run is keyed as soon as its inputs are
known, restored in the driver when its key is in the store (one stat per output file), else
restored from the remote cache when one is given and holds it (`remote.py`), and submitted
otherwise. Executors return only output records (digests); artifacts never travel.

CPU slots: a run takes min(its stage's cpus, the executor's slots (--jobs), the machine's slots)
from this process's budget and, for executors on this machine, the same number from the
machine-wide slot table (`slots.py`) that all gloss processes share; it runs with that many
threads. While the table has no slots for the next run, the driver waits (polling every
POLL_S seconds) and the display says who holds them.
"""

from __future__ import annotations

import contextlib
import gc
import graphlib
import time
from collections import defaultdict, deque
from collections.abc import Iterable
from concurrent.futures import FIRST_COMPLETED, BrokenExecutor, Future, wait
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from .dag import Dag
from .display import Display, QuietDisplay
from .executors import Executor
from .explain import diff_fields
from .plan import KeyMaker, Node, Plan, PlanError, build_plan, input_paths
from .slots import SlotGrant, SlotTable
from .store import Store
from .worker import RunResult, RunSpec, read_progress

if TYPE_CHECKING:
    from .remote import Remote

POLL_S = 0.5  # how often the driver looks at finished runs, progress and free machine slots


@contextlib.contextmanager
def _gc_paused():
    """Building the plan, reading the DAG's record and restoring cached runs allocate many
    objects that all stay alive, so cyclic collections there find nothing and only cost time
    (decoding the 3.5 MB record of 9000 runs: 0.053 s with the collector on, 0.036 s off).
    Afterwards they go straight to the oldest generation (freeze, then unfreeze: two list
    splices), where the next young collection does not walk them all once more (0.011 s)."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.freeze()
            gc.unfreeze()
            gc.enable()


@dataclass
class Summary:
    ran: int = 0
    restored: int = 0
    from_remote: int = 0  # of the restored, those that came from the remote cache
    failed: int = 0
    skipped: int = 0
    not_run: int = 0
    seconds: float = 0.0
    failures: list[Node] = field(default_factory=list)
    nodes: list[Node] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.failed == 0 and self.skipped == 0 and self.not_run == 0

    def line(self) -> str:
        extra = ""
        if self.skipped:
            extra += f" skipped={self.skipped}"
        if self.not_run:
            extra += f" not_run={self.not_run}"
        if self.from_remote:
            extra += f" from_remote={self.from_remote}"
        return (f"ran={self.ran} restored={self.restored} failed={self.failed}{extra} "
                f"seconds={self.seconds:.2f}")


@dataclass
class NodeStatus:
    node: Node
    state: str  # cached | will-run
    reasons: list[str]


class Runner:
    def __init__(self, dag: Dag, store: Store, executor: Executor | None = None, *,
                 targets: list[str] | None = None, meshes: list[str] | None = None,
                 force: Iterable[str] = (), keep_going: bool | None = None,
                 display: Display | None = None, echo_log: bool = False,
                 pinned: bool = False, machine: SlotTable | None = None,
                 remote: Remote | None = None):
        """`machine`: the machine's slot table for an executor on this machine (default: the
        one $GLOSS_MACHINE_SLOTS and $GLOSS_SLOT_DIR name, opened when the run starts).
        `remote`: a read-through cache that runs missing from the store are restored from."""
        self.dag, self.store, self.executor = dag, store, executor
        self.machine, self.remote = machine, remote
        with _gc_paused():
            self.plan: Plan = build_plan(dag, targets, meshes)
            self.state = store.read_dag_state(dag.name)
        self.force = set(force)
        unknown = self.force - set(dag.instances)
        if unknown:
            raise PlanError(f"--force names unknown stage instance(s) {sorted(unknown)}; "
                             f"instances: {', '.join(dag.instances)}")
        self.keep_going = dag.keep_going if keep_going is None else keep_going
        self.display = display or QuietDisplay()
        self.echo_log, self.pinned = echo_log, pinned
        self.keys = KeyMaker(dag, store)
        self.whole = not targets and not meshes  # the plan is every run of the DAG
        with _gc_paused():
            self.keys.stamp = self.keys.basis()[:16]
        self.keys.recorded = dict(self.state["nodes"])  # a copy: saves replace its entries

    # --- shared resolution ---------------------------------------------------------------
    def _restore(self, node: Node, discard: bool = True) -> bool:
        """Key the node and restore it from the store if possible (a corrupted output is
        removed, unless `discard` is False: inspection only reads), else from the remote
        cache, before the run is left to compute."""
        if not self.keys.key(node):
            return False
        if node.instance.name in self.force:
            return False
        cached = self.state["nodes"].get(node.id)
        outputs = self.store.valid_outputs(node.key, cached, discard=discard)
        if outputs is None and discard and self.remote is not None:
            outputs = self.remote.restore(self.store, node.key)
            node.from_remote = outputs is not None
        if outputs is None:
            return False
        node.outputs = outputs
        node.state = "restored"
        return True

    def _spec(self, node: Node, cpus: int) -> RunSpec:
        """The run spec of `node`, to run with `cpus` threads (not part of its key)."""
        paths, entries = input_paths(self.store, node)
        fields = self.keys.fields(node)
        stage = node.instance.stage
        params = self.dag.params_for(node.instance.name, node.mesh.id if node.mesh else None)
        return RunSpec(
            key=node.key, store_root=str(self.store.root), module=stage.module,
            stage_name=stage.name, instance=node.instance.name, dag=self.dag.name,
            mesh=node.mesh, params=params.model_dump(mode="python"),
            meshes=self.dag.meshes if stage.scope == "all_meshes" else [],
            inputs=paths, manifest_inputs=entries, fields=fields,
            code_modules=self.keys.code(stage.module).modules, seed=fields["seed"],
            cpus=cpus, gpus=stage.resources.gpus, warm=stage.warm,
            force=node.instance.name in self.force,
            pinned=self.pinned, echo_log=self.echo_log,
            sys_path=[str(self.dag.project_root)],
        )

    # --- status --------------------------------------------------------------------------
    def status(self) -> list[NodeStatus]:
        """What a run would do, per node; reads the store and changes nothing in it."""
        with _gc_paused():
            return [self._status(node) for node in self.plan.nodes]

    def _status(self, node: Node) -> NodeStatus:
        waiting = [d for d in node.upstream() if d.outputs is None]
        if waiting:
            names = sorted({d.instance.name for d in waiting})
            return NodeStatus(node, "will-run", [f"upstream {', '.join(names)} will run"])
        if self._restore(node, discard=False):
            return NodeStatus(node, "cached", [])
        return NodeStatus(node, "will-run", self._reasons(node))

    def _last_seconds(self, per_instance: int = 3) -> None:
        """`node.last_seconds` from the manifests of the last runs recorded in this DAG (for an
        instance with none here, in the store's other DAGs: a scratch DAG over a benchmark's
        store), for at most `per_instance` nodes of each stage instance (the ETA's guess for an
        instance none of whose runs has finished yet in this run; a few manifests, whatever the
        DAG's size)."""
        records = [self.state["nodes"]]
        here = {node_id.split("@")[0] for node_id in self.state["nodes"]}
        if any(name not in here for name in self.dag.instances):
            records += [state.get("nodes", {}) for state in self.store.dag_states()
                        if state.get("dag") != self.dag.name]
        asked: dict[str, int] = defaultdict(int)
        for node in self.plan.nodes:
            if asked[node.instance.name] >= per_instance:
                continue
            prev = next((r[node.id] for r in records if node.id in r), None)
            if prev is None:
                continue
            asked[node.instance.name] += 1
            manifest = self.store.read_manifest(prev["key"]) or {}
            seconds = manifest.get("timings", {}).get("seconds")
            node.last_seconds = float(seconds) if isinstance(seconds, int | float) else None

    def _reasons(self, node: Node) -> list[str]:
        if node.instance.name in self.force:
            return ["forced"]
        prev = self.state["nodes"].get(node.id)
        if prev is None:
            return ["never run in this DAG"]
        if prev["key"] == node.key:
            return ["outputs missing or corrupted in the store"]
        manifest = self.store.read_manifest(prev["key"])
        if manifest is None:
            return ["previous run no longer in the store"]
        new_modules = self.keys.code(node.instance.stage.module).modules
        return diff_fields(manifest["fields"], self.keys.fields(node), manifest.get("code_modules"),
                           new_modules) or ["key changed"]

    def explain(self, instance: str, mesh: str | None) -> list[str]:
        """What changed in the key of (instance, mesh) since its last run in this DAG."""
        target = f"{instance}@{mesh or '*'}"
        for st in self.status():
            if st.node.id == target:
                if st.state == "cached":
                    return [f"{target} is cached (key {st.node.key[:16]}): nothing changed"]
                return [f"{target} will run:"] + [f"  {r}" for r in st.reasons]
        raise ValueError(f"{target} is not part of this DAG's plan; check the stage name and "
                         "--mesh")

    # --- pull ----------------------------------------------------------------------------
    def pull(self) -> list[Node]:
        """Restore every run of the plan from the store, or else from the remote, in plan
        order (a run's key needs its inputs' digests), and record them as the DAG's latest runs,
        view links included. Returns the runs left without outputs: not on the remote, or
        downstream of one that is not."""
        assert self.remote is not None, "Runner.pull needs a remote"
        missing = [node for node in self.plan.nodes
                   if any(d.outputs is None for d in node.upstream()) or not self._restore(node)]
        self._save_state(closing=True)
        self.store.stat_cache.save()
        self.dag.declarations.save()
        return missing

    # --- run -----------------------------------------------------------------------------
    def run(self) -> Summary:
        assert self.executor is not None, "Runner.run needs an executor"
        start = time.time()
        summary = Summary(nodes=self.plan.nodes)
        queue: deque[Node] = deque()
        running: dict[Future, list[Node]] = {}
        by_key: dict[str, Future] = {}
        retried: set[str] = set()  # keys whose worker died once: retried one at a time
        isolating: set[str] = set()
        machine = self._machine()
        budget = min(self.executor.slots, machine.size) if machine else self.executor.slots
        held: dict[Future, tuple[int, SlotGrant | None]] = {}  # slots of each run in flight
        used = 0
        waiting: str | None = None  # why the next run waits for the machine's slots
        stopping = False
        self._last_seconds()
        self.display.start(self.plan.nodes)

        last_save = time.monotonic()

        def show_waiting(reason: str | None) -> None:
            nonlocal waiting
            if reason != waiting:
                self.display.waiting(reason)
                waiting = reason

        def finish(node: Node) -> None:
            nonlocal last_save
            sorter.done(node)
            self.display.node_done(node)
            if node.state == "failed":
                summary.failures.append(node)
            if node.state == "ran":  # results of a long batch are readable as they come
                for record in node.outputs.values():
                    self.store.update_view(self.dag.name, node.mesh_id, node.instance.name,
                                           record["file"].rstrip("/"), record)
                if time.monotonic() - last_save > 30:
                    self._save_state()
                    last_save = time.monotonic()

        try:
            # First restore, in plan (topological) order, every run whose upstream runs are all
            # restored: on a re-run that is most of them, and they need no scheduling. What
            # is left is scheduled as before, with its restored upstream runs done already.
            left: list[Node] = []
            with _gc_paused():
                for node in self.plan.nodes:
                    if all(d.state == "restored" for d in node.upstream()) and self._restore(node):
                        self.display.node_done(node)
                    else:
                        left.append(node)
            sorter = graphlib.TopologicalSorter(
                {n: {d for d in n.upstream() if d.state != "restored"} for n in left})
            sorter.prepare()
            while sorter.is_active():
                for node in sorter.get_ready():
                    if stopping:
                        node.state = "not_run"
                        finish(node)
                    elif any(d.state in ("failed", "skipped", "not_run") for d in node.upstream()):
                        node.state = "skipped"
                        node.error = "an upstream run failed"
                        finish(node)
                    elif self._restore(node):
                        finish(node)
                    else:
                        queue.append(node)
                while queue and not stopping:
                    node = queue[0]
                    if node.key in by_key:  # same work already in flight: share it
                        queue.popleft()
                        running[by_key[node.key]].append(node)
                        continue
                    need = min(node.instance.stage.resources.cpus, budget)
                    if (isolating and running) or (used and used + need > budget):
                        break
                    grant = machine.try_acquire(need) if machine else None
                    if machine and grant is None:  # other gloss processes hold the slots
                        show_waiting(machine.waiting_line(need))
                        break
                    show_waiting(None)
                    queue.popleft()
                    cpus = need if machine else node.instance.stage.resources.cpus
                    node.state = "running"
                    self.display.node_started(node)  # before submit: inline runs there
                    future = self.executor.submit(self._spec(node, cpus))
                    if grant is not None:  # given back as soon as the run ends
                        future.add_done_callback(lambda _, g=grant: g.release())
                    running[future] = [node]
                    by_key[node.key] = future
                    held[future] = (need, grant)
                    used += need
                    if future.done():  # ran in the driver (inline): record it before the next
                        break
                if not running:
                    if queue and stopping:
                        for node in queue:
                            node.state = "not_run"
                            finish(node)
                        queue.clear()
                    elif queue:  # waiting for the machine's slots, with nothing of ours running
                        time.sleep(POLL_S)
                    continue
                done, _ = wait(list(running), timeout=POLL_S, return_when=FIRST_COMPLETED)
                if not done:
                    self.display.progress({n.id: read_progress(self.store, n.key)
                                           for nodes in running.values() for n in nodes})
                    continue
                for future in done:
                    nodes = running.pop(future)
                    key = nodes[0].key
                    by_key.pop(key, None)
                    used -= held.pop(future)[0]
                    isolating.discard(key)
                    try:
                        result: RunResult = future.result()
                    except BrokenExecutor:  # the local pool's worker died
                        self.executor.restart()
                        if key not in retried:
                            retried.add(key)
                            isolating.add(key)
                            queue.extendleft(reversed(nodes))
                            continue
                        result = RunResult(key, None, True, error="the worker process died (killed "
                                           "or crashed) on two attempts; see the log",
                                           log=str(self.store.log_path(key)))
                    except Exception as exc:  # an executor-level failure: report, driver stays up
                        result = RunResult(key, None, True, error=f"{type(exc).__name__}: {exc}",
                                           log=str(self.store.log_path(key)))
                    for node in nodes:
                        self._record(node, result)
                        finish(node)
                    if result.error and not self.keep_going:
                        stopping = True
                        if machine:
                            machine.stop_waiting()
        except KeyboardInterrupt:  # what finished is recorded: the next run restores it
            self._save_state()
            self.store.stat_cache.save()
            self.dag.declarations.save()
            self.display.finish(summary)
            raise
        finally:
            for _, grant in held.values():
                if grant is not None:
                    grant.release()
            if machine:
                machine.stop_waiting()
        for node in self.plan.nodes:
            summary.ran += node.state == "ran"
            summary.restored += node.state == "restored"
            summary.from_remote += node.state == "restored" and node.from_remote
            summary.failed += node.state == "failed"
            summary.skipped += node.state == "skipped"
            summary.not_run += node.state == "not_run"
        self._save_state(closing=True)
        self.store.stat_cache.save()
        self.dag.declarations.save()
        summary.seconds = time.time() - start
        self.display.finish(summary)
        return summary

    def _machine(self) -> SlotTable | None:
        """The machine's slot table when the executor runs stages on this machine (Ray
        schedules by its own resources and is left out)."""
        if not self.executor.on_this_machine:
            return None
        return self.machine or SlotTable.from_env()

    def _record(self, node: Node, result: RunResult) -> None:
        node.seconds, node.log = result.seconds, result.log
        if result.error:
            node.state, node.error = "failed", result.error
            return
        node.outputs = result.outputs
        node.state = "ran" if result.computed else "restored"

    def _save_state(self, closing: bool = False) -> None:
        """Record the latest run of every node (for status, explain and gc) and its views.
        `closing` (the end of a run or pull): when that run covered the whole DAG and every run
        has its outputs, every run's record is stamped with the plan's basis (see plan.py); a
        run recorded otherwise has no stamp."""
        nodes = self.state["nodes"]
        fresh_views = not (self.store.root / "views" / self.dag.name).exists()
        closed = closing and self.whole and all(n.outputs is not None for n in self.plan.nodes)
        changed = False
        for node in self.plan.nodes:
            if node.outputs is None:
                continue
            prev = nodes.get(node.id)
            moved = (prev is None or prev.get("key") != node.key
                     or prev.get("outputs") != node.outputs)
            if moved or (closed and prev.get("basis") != self.keys.stamp):
                mtime = self.store.manifest_path(node.key).stat().st_mtime_ns
                entry = {"key": node.key, "manifest_mtime_ns": mtime, "outputs": node.outputs}
                nodes[node.id] = {**entry, "basis": self.keys.stamp} if closed else entry
                changed = True
            if not (moved or fresh_views):
                continue
            for record in node.outputs.values():
                self.store.update_view(self.dag.name, node.mesh_id, node.instance.name,
                                       record["file"].rstrip("/"), record)
        if changed or "file" not in self.state:
            self.state["file"] = str(self.dag.path)
            self.store.write_dag_state(self.dag.name, self.state)

    def outputs_of(self, node: Node) -> dict[str, Any]:
        """Readable view paths of a node's outputs."""
        base = self.store.root / "views" / self.dag.name / node.mesh_id / node.instance.name
        return {name: base / r["file"].rstrip("/") for name, r in (node.outputs or {}).items()}
