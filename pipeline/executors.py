"""Executors run `worker.execute(spec)` somewhere and return a future of its `RunResult`.

The interface is small on purpose: `slots` (the CPUs its runs may use at once: --jobs),
`on_this_machine` (whether runs take slots from the machine-wide table of `slots.py`), `submit`,
`restart` (after a worker died) and `shutdown`. The Ray executor lives in `ray_executor.py`.
"""

from __future__ import annotations

import os
from concurrent.futures import Future
from typing import TYPE_CHECKING, Protocol

from .worker import RunResult, RunSpec, execute

if TYPE_CHECKING:
    from concurrent.futures import ProcessPoolExecutor


class Executor(Protocol):
    slots: int
    on_this_machine: bool

    def submit(self, spec: RunSpec) -> Future[RunResult]: ...

    def restart(self) -> None: ...

    def shutdown(self) -> None: ...


class InlineExecutor:
    """Runs each stage in the driver process, one at a time (debugging, tests, tiny DAGs), with
    up to `jobs` threads."""

    on_this_machine = True

    def __init__(self, jobs: int = os.cpu_count() or 1):
        if jobs < 1:
            raise ValueError(f"--jobs must be at least 1, got {jobs}")
        self.slots = jobs

    def submit(self, spec: RunSpec) -> Future[RunResult]:
        future: Future[RunResult] = Future()
        try:
            future.set_result(execute(spec))
        except BaseException as exc:  # handed to the driver through the future
            future.set_exception(exc)
        return future

    def restart(self) -> None:
        pass

    def shutdown(self) -> None:
        pass


class LocalExecutor:
    """A pool of `jobs` worker processes on this machine (spawned, so no state is inherited),
    started at the first submit: a run with nothing to compute starts no process."""

    on_this_machine = True

    def __init__(self, jobs: int):
        if jobs < 1:
            raise ValueError(f"--jobs must be at least 1, got {jobs}")
        self.slots = jobs
        self._pool: ProcessPoolExecutor | None = None

    def submit(self, spec: RunSpec) -> Future[RunResult]:
        if self._pool is None:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            self._pool = ProcessPoolExecutor(self.slots,
                                             mp_context=multiprocessing.get_context("spawn"))
        return self._pool.submit(execute, spec)

    def restart(self) -> None:
        """Drop the pool once it is broken (a worker was killed): the next submit starts a new
        one; a healthy pool is kept."""
        if self._pool is not None and getattr(self._pool, "_broken", False):
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None

    def shutdown(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)


def make_executor(kind: str, jobs: int, ray_address: str | None = None) -> Executor:
    if kind == "inline":
        return InlineExecutor(jobs)
    if kind == "local":
        return LocalExecutor(jobs)
    if kind == "ray":
        from .ray_executor import RayExecutor

        return RayExecutor(address=ray_address, jobs=jobs)
    raise ValueError(f"unknown executor {kind!r}; choose inline, local or ray")
