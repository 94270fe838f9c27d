"""The Ray executor: each (stage, mesh) run becomes a Ray task on a cluster of many machines.

The driver decides what is cached; workers run `worker.execute` on a store that every node
mounts at the same path, and return output records (digests) only. Per-key lock files in the
store make concurrent drivers compute each key once.

- Resources: a run asks Ray for the stage's declared CPUs and GPUs. A GPU request on a cluster
  without GPUs becomes 0 (with a one-time warning) instead of waiting forever; a request larger
  than any node is lowered to the largest node. Thread pools are pinned to the declared CPUs by
  `worker.execute` either way. Ray's resources are what shares a node among drivers: the
  machine-wide slot table of the local executors (`slots.py`, GLOSS_MACHINE_SLOTS) is not used.
- Retries: a run whose worker process dies (killed, out of memory, node lost) is retried up to
  `max_retries` times. Nothing of the dead attempt is published: its manifest is never written.
- Warm stages (`@stage(warm=True)`, which load a big model through `ctx.warm`) run in long-lived
  Ray actors, one pool per (stage module, resources), so the model stays loaded from mesh to
  mesh. An actor holds its resources while it lives: a plain run that fits an idle actor runs in
  it, idle actors are released when plain runs need their resources, and after `warm_idle_s`
  seconds without work (so another driver's runs on the cluster are not starved).

A local cluster (no address given, no $RAY_ADDRESS) is started on the first submitted run, so a
fully cached re-run never pays for it.
"""

from __future__ import annotations

import contextlib
import logging
import os
import platform
import threading
import time
import uuid
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

from .store import Store
from .worker import RunResult, RunSpec, execute

INSTALL_HINT = "pip install 'gloss-pipeline[ray]'"
# The folder holding the `pipeline` package: put on the PYTHONPATH of a cluster's workers, so a
# checkout on a shared filesystem needs no install on the nodes.
PROJECT_ROOT = str(Path(__file__).resolve().parents[1])
LOCAL_OBJECT_STORE_BYTES = 256 * 1024**2  # runs return digests only: a small object store

log = logging.getLogger("gloss.ray")


def store_id(root: str) -> str:
    """The identity of the store at `root` (made on first use): workers compare it with the
    driver's to be sure they write into the same store, not a node-local folder of that name."""
    path = Path(root) / "cache" / "store-id"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".store-id.{uuid.uuid4().hex}")
        tmp.write_text(uuid.uuid4().hex)
        with contextlib.suppress(FileExistsError):  # another driver made it first
            os.link(tmp, path)
        tmp.unlink()
    return path.read_text()


def run_on_node(spec: RunSpec, driver_store_id: str) -> RunResult:
    """What a Ray worker runs: `worker.execute(spec)`, once this node is seen to share the
    driver's store."""
    try:
        seen = (Path(spec.store_root) / "cache" / "store-id").read_text()
    except OSError:
        seen = None
    if seen != driver_store_id:
        what = "does not exist" if seen is None else "is a different folder than the driver's"
        return RunResult(spec.key, None, computed=True, error=(
            f"the store {spec.store_root} {what} on Ray node {platform.node()}: put the store "
            "on a filesystem that every node mounts at the same path (--store or GLOSS_STORE); "
            "no log was written"))
    return execute(spec)


class WarmWorker:
    """A long-lived Ray actor that runs stage runs; what `ctx.warm` loads stays loaded in it."""

    def run(self, spec: RunSpec, driver_store_id: str) -> RunResult:
        return run_on_node(spec, driver_store_id)


class Need(NamedTuple):
    """The resources one run takes on the cluster."""

    cpus: int
    gpus: int


@dataclass(eq=False)
class _Actor:
    handle: Any
    pool: tuple[str, Need]  # (stage module, resources)
    need: Need
    busy: int = 0  # calls submitted and not finished
    idle_since: float = field(default_factory=time.monotonic)


class RayExecutor:
    """Submit runs to a Ray cluster: `address` (or $RAY_ADDRESS), else a local one of `jobs` CPUs.

    slots       : the cluster's CPUs (for a local cluster not started yet: `jobs`)
    max_retries : extra attempts for a run whose worker process died
    warm_idle_s : seconds an idle warm actor is kept before its resources are released
    """

    on_this_machine = False  # Ray schedules by its own resources, not the machine's slot table

    def __init__(self, address: str | None = None, jobs: int = os.cpu_count() or 1,
                 max_retries: int = 2, warm_idle_s: float = 60.0):
        try:
            import ray
        except ImportError as exc:
            raise ImportError(f"--executor ray needs Ray, which is not installed: "
                              f"{INSTALL_HINT}") from exc
        if jobs < 1:
            raise ValueError(f"--jobs must be at least 1, got {jobs}")
        if max_retries < 0:
            raise ValueError(f"max_retries must be 0 or more, got {max_retries}")
        self._ray = ray
        self.address = address or os.environ.get("RAY_ADDRESS") or None
        self.jobs, self.max_retries, self.warm_idle_s = jobs, max_retries, warm_idle_s
        self._connected = False
        self._total = Need(jobs, 0)
        self._largest_node = Need(jobs, 0)
        self._remote_run: Any = None  # ray.remote(run_on_node), once connected
        self._warm_class: Any = None  # ray.remote(WarmWorker), once connected
        self._tasks: dict[Need, Any] = {}
        self._store_ids: dict[str, str] = {}
        self._actors: list[_Actor] = []
        self._plain = Need(0, 0)  # resources of runs in flight as plain tasks
        self._guard = threading.Lock()
        self._warned: set[tuple[str, str]] = set()
        self._stop = threading.Event()
        self._reaper: threading.Thread | None = None

    # --- the executor interface ----------------------------------------------------------
    @property
    def slots(self) -> int:
        if self.address is not None:
            self._connect()
        return self._total.cpus

    def submit(self, spec: RunSpec) -> Future[RunResult]:
        self._connect()
        need = self._fit(spec)
        if spec.store_root not in self._store_ids:
            self._store_ids[spec.store_root] = store_id(spec.store_root)
        args = (spec, self._store_ids[spec.store_root])
        with self._guard:
            actor = (self._warm_actor(spec.module, need) if spec.warm else
                     self._idle_actor(lambda a: need.gpus == 0 and a.need.cpus >= need.cpus))
            if actor is not None:
                actor.busy += 1
                ref = actor.handle.run.remote(*args)
            else:
                self._plain = Need(self._plain.cpus + need.cpus, self._plain.gpus + need.gpus)
                ref = self._task(need).remote(*args)
            self._release_overcommitted()
        out: Future[RunResult] = Future()
        ref.future().add_done_callback(lambda done: self._settle(done, out, spec, need, actor))
        return out

    def restart(self) -> None:
        """Nothing to do: Ray replaces dead worker processes and retries their runs itself."""

    def shutdown(self) -> None:
        self._stop.set()
        if not self._connected:
            return
        with self._guard:
            for actor in self._actors:
                self._ray.kill(actor.handle)
            self._actors.clear()
        self._ray.shutdown()
        self._connected = False

    # --- connecting ----------------------------------------------------------------------
    def _connect(self) -> None:
        if self._connected:
            return
        ray = self._ray
        if self.address is None:  # its workers inherit this process's environment and path
            ray.init(address="local", num_cpus=self.jobs, include_dashboard=False,
                     object_store_memory=LOCAL_OBJECT_STORE_BYTES, logging_level=logging.WARNING)
        else:  # nodes have their own environment: add the project to their Python path
            try:
                ray.init(address=self.address, logging_level=logging.WARNING, runtime_env={
                    "env_vars": {"PYTHONPATH": f"{PROJECT_ROOT}{os.pathsep}${{PYTHONPATH}}"}})
            except Exception as exc:  # Ray's own error, with what to check added
                raise ConnectionError(
                    f"could not join the Ray cluster at {self.address} (from --ray-address or "
                    f"RAY_ADDRESS): {exc}. Check that `ray status --address {self.address}` "
                    "answers, or give neither for a local cluster") from exc
        self._connected = True
        self._remote_run, self._warm_class = ray.remote(run_on_node), ray.remote(WarmWorker)
        total = ray.cluster_resources()
        nodes = [n["Resources"] for n in ray.nodes() if n["Alive"]]
        self._total = Need(int(total.get("CPU", 0)), int(total.get("GPU", 0)))
        self._largest_node = Need(max(int(r.get("CPU", 0)) for r in nodes),
                                  max(int(r.get("GPU", 0)) for r in nodes))
        if self._total.cpus < 1:
            raise RuntimeError(f"the Ray cluster at {self.address} has no CPUs; start its nodes "
                               "with `ray start --num-cpus=N`")

    def _fit(self, spec: RunSpec) -> Need:
        """The stage's declared resources, lowered to what the largest node has."""
        largest = self._largest_node
        need = Need(min(spec.cpus, largest.cpus), min(spec.gpus, largest.gpus))
        for kind, want, got in (("CPU", spec.cpus, need.cpus), ("GPU", spec.gpus, need.gpus)):
            if got < want and (spec.stage_name, kind) not in self._warned:
                self._warned.add((spec.stage_name, kind))
                if kind == "GPU" and got == 0:
                    where = "has no GPUs"
                else:
                    where = f"has at most {got} {kind}s per node"
                log.warning("stage %r declares %d %s(s) but the Ray cluster %s: its runs get %d "
                            "(results are the same; only speed differs)", spec.stage_name, want,
                            kind, where, got)
        return need

    def _task(self, need: Need) -> Any:
        if need not in self._tasks:
            self._tasks[need] = self._remote_run.options(
                num_cpus=need.cpus, num_gpus=need.gpus, max_retries=self.max_retries)
        return self._tasks[need]

    # --- warm actors (call with the guard held) -----------------------------------------
    def _idle_actor(self, fits: Callable[[_Actor], bool]) -> _Actor | None:
        idle = [a for a in self._actors if a.busy == 0 and fits(a)]
        return min(idle, key=lambda a: a.idle_since) if idle else None

    def _warm_actor(self, module: str, need: Need) -> _Actor:
        """An idle actor of the run's pool, a new one while the cluster has room for more, else
        the least busy one (Ray queues the call)."""
        pool = [a for a in self._actors if a.pool == (module, need)]
        if idle := [a for a in pool if a.busy == 0]:
            return idle[0]
        size = min(self._total.cpus // max(need.cpus, 1),
                   self._total.gpus // need.gpus if need.gpus else self._total.cpus)
        if len(pool) >= max(size, 1):
            return min(pool, key=lambda a: a.busy)
        handle = self._warm_class.options(
            num_cpus=need.cpus, num_gpus=need.gpus, max_restarts=-1,
            max_task_retries=self.max_retries).remote()
        actor = _Actor(handle, (module, need), need)
        self._actors.append(actor)
        if self._reaper is None:
            self._reaper = threading.Thread(target=self._reap, daemon=True,
                                            name="gloss-ray-reaper")
            self._reaper.start()
        return actor

    def _release(self, actor: _Actor) -> None:
        self._actors.remove(actor)
        self._ray.kill(actor.handle)

    def _held(self) -> Need:
        """What plain runs in flight and all live actors hold on the cluster."""
        return Need(self._plain.cpus + sum(a.need.cpus for a in self._actors),
                    self._plain.gpus + sum(a.need.gpus for a in self._actors))

    def _release_overcommitted(self) -> None:
        """Release idle actors, oldest first, while actors and plain runs together want more
        than the cluster has (the plain runs would otherwise wait on idle actors forever)."""
        for actor in sorted((a for a in self._actors if a.busy == 0), key=lambda a: a.idle_since):
            held = self._held()
            cpus_over, gpus_over = held.cpus > self._total.cpus, held.gpus > self._total.gpus
            if not (cpus_over or gpus_over):
                return
            if (cpus_over and actor.need.cpus) or (gpus_over and actor.need.gpus):
                self._release(actor)

    def _reap(self) -> None:
        while not self._stop.wait(1.0):
            with self._guard:
                now = time.monotonic()
                for actor in [a for a in self._actors if a.busy == 0
                              and now - a.idle_since > self.warm_idle_s]:
                    self._release(actor)

    # --- results -------------------------------------------------------------------------
    def _settle(self, done: Future, out: Future[RunResult], spec: RunSpec, need: Need,
                actor: _Actor | None) -> None:
        with self._guard:
            if actor is None:
                self._plain = Need(self._plain.cpus - need.cpus, self._plain.gpus - need.gpus)
            else:
                actor.busy -= 1
                actor.idle_since = time.monotonic()
            self._release_overcommitted()
        exceptions = self._ray.exceptions
        try:
            out.set_result(done.result())
        except exceptions.RayTaskError as exc:  # raised by the engine code itself: pass it on
            out.set_exception(exc.cause if isinstance(exc.cause, Exception) else exc)
        except exceptions.RayError as exc:  # the worker (or its node) died on every attempt
            out.set_result(RunResult(
                spec.key, None, computed=True, log=str(Store(spec.store_root).log_path(spec.key)),
                error=f"the Ray worker running it died on {self.max_retries + 1} attempts "
                      f"(killed, out of memory, or its node was lost): {type(exc).__name__}"))
