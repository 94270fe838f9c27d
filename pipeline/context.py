"""What a stage's `run` receives: parameters, inputs, outputs, randomness, logging, progress."""

from __future__ import annotations

import json
import logging
import os
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any, Generic, TypeVar

if TYPE_CHECKING:
    import numpy as np


P = TypeVar("P")
T = TypeVar("T")

# What `Context.warm` keeps alive for the life of the worker process.
_warm: dict[str, Any] = {}


@dataclass(frozen=True)
class MeshEntry:
    """One mesh of a DAG: an id and either a source file or a `generate` spec (opaque to the
    engine; the stage that reads the mesh's source interprets it)."""

    id: str
    path: Path | None = None
    generate: dict[str, Any] | None = None


class Progress:
    """Progress of one run: `total` steps, `advance()`, and free-form metrics (loss, steps/s).

    It is written, throttled, to a small JSON file the driver shows while the run goes on, and
    to the run's log every ~10% of the way. `done` is work already done before this run (a
    resumed run): the time left is measured over the work done in this run, at the pace of its
    last `RATE_WINDOW` seconds (so a run that slows down, e.g. beside another heavy process,
    says so).
    """

    RATE_WINDOW = 30.0

    def __init__(self, path: Path | None, log: logging.Logger, total: int, desc: str,
                 done: int = 0):
        self._path, self._log = path, log
        self.total, self.desc = max(int(total), 0), desc
        self.done = min(max(int(done), 0), self.total) if self.total else max(int(done), 0)
        self.metrics: dict[str, float] = {}
        self._last_write = 0.0
        self._last_logged_tenth = -1
        self._start = time.monotonic()
        self._samples: deque[tuple[float, int]] = deque([(self._start, self.done)])
        self._write(force=True)

    def left(self) -> float | None:
        """Seconds still needed at the recent pace; None until some work was done here."""
        now = time.monotonic()
        while len(self._samples) > 1 and now - self._samples[1][0] >= self.RATE_WINDOW:
            self._samples.popleft()
        since, done_then = self._samples[0]
        if not self.total or self.done <= done_then:
            return None
        return (now - since) / (self.done - done_then) * (self.total - self.done)

    def advance(self, n: int = 1, **metrics: float) -> None:
        self.done = min(self.done + n, self.total) if self.total else self.done + n
        self.metrics.update({k: float(v) for k, v in metrics.items()})
        now = time.monotonic()
        if now - self._samples[-1][0] >= 1.0:
            self._samples.append((now, self.done))
        self._write()

    def _write(self, force: bool = False) -> None:
        now = time.monotonic()
        tenth = int(10 * self.done / self.total) if self.total else 0
        if tenth != self._last_logged_tenth:
            self._last_logged_tenth = tenth
            extra = " ".join(f"{k}={v:.4g}" for k, v in self.metrics.items())
            self._log.info("%s: %d/%d %s", self.desc, self.done, self.total, extra)
        if self._path is None or (not force and now - self._last_write < 0.5
                                  and self.done < self.total):
            return
        self._last_write = now
        state = {"desc": self.desc, "done": self.done, "total": self.total,
                 "elapsed": now - self._start, "left": self.left(), "metrics": self.metrics}
        tmp = self._path.with_name(self._path.name + ".tmp")
        tmp.write_text(json.dumps(state))
        os.replace(tmp, self._path)


@dataclass
class Context(Generic[P]):
    """The run context handed to a stage.

    params  : the validated parameters (ExternalPath fields resolved to absolute paths)
    inputs  : input name -> read-only path (None for a missing optional input; for an
              all-meshes stage reading a per-mesh output, a dict mesh id -> path)
    outputs : output name -> path to write (folders exist and are empty; files do not exist)
    mesh    : the mesh of a per-mesh run (None for an all-meshes run); meshes: all of the DAG's
              meshes, for an all-meshes run (empty for a per-mesh run)
    rng     : numpy Generator seeded from (DAG seed, mesh id, stage name); seed: that seed, for
              torch.Generator(...).manual_seed(ctx.seed)
    scratch : a folder kept per cache key across failed or killed runs, removed once the result
              is published: checkpoint here to resume (created on first use)
    """

    params: P
    inputs: dict[str, Any]
    outputs: dict[str, Path]
    mesh: MeshEntry | None
    meshes: list[MeshEntry]
    seed: int
    scratch_dir: Path
    log: logging.Logger
    cpus: int = 1
    _secrets: dict[str, str] = field(default_factory=dict, repr=False)
    _progress_path: Path | None = None

    @cached_property
    def rng(self) -> np.random.Generator:
        import numpy as np

        return np.random.default_rng(self.seed)

    @property
    def scratch(self) -> Path:
        self.scratch_dir.mkdir(parents=True, exist_ok=True)
        return self.scratch_dir

    def progress(self, total: int, desc: str = "", done: int = 0) -> Progress:
        """Progress of `total` units, `done` of them already (a run resumed from scratch)."""
        return Progress(self._progress_path, self.log, total, desc or "progress", done)

    def warm(self, name: str, factory: Callable[[], T]) -> T:
        """An object kept for the life of this worker process, built by `factory` once: a loaded
        model reused across meshes. `name` must identify what the factory builds (e.g. include
        the weights' path and digest); the object must not carry per-run state."""
        if name not in _warm:
            self.log.info("loading %s", name)
            _warm[name] = factory()
        return _warm[name]

    def secret(self, field_name: str) -> str:
        """The value of the environment variable a SecretEnv parameter names."""
        env = getattr(self.params, field_name)
        value = os.environ.get(env) if env else None
        if not value:
            raise RuntimeError(
                f"parameter {field_name!r} names environment variable {env!r}, which is not set: "
                f"export {env}=... before `gloss run` (its value never enters the store)"
            )
        self._secrets[field_name] = value
        return value
