"""Executing one stage run: lock, run in a fresh folder, publish, release.

`execute(spec)` is what every executor runs, in whatever process or machine: it needs only the
store on a shared path and the project importable. It returns output digests and records, never
the artifacts themselves. Publication order makes crashes harmless: blobs first, the manifest last
(temp file + rename), so a run killed at any point leaves no manifest and is redone next time.
"""

from __future__ import annotations

import importlib
import json
import logging
import os
import platform
import shutil
import sys
import time
import traceback
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .context import Context, MeshEntry
from .hashing import module_name
from .stage import Stage, path_fields
from .store import SCHEMA, Store

THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
              "NUMEXPR_NUM_THREADS", "VECLIB_MAXIMUM_THREADS")
# OpenMP threads that finished their work sleep instead of spinning for more (GNU and Intel
# OpenMP): a spinning thread burns a CPU that another gloss process on the machine was granted.
PASSIVE_WAIT_ENV = {"OMP_WAIT_POLICY": "PASSIVE", "KMP_BLOCKTIME": "0"}


@dataclass
class RunSpec:
    """Everything a worker needs to run one (stage instance, mesh). Picklable."""

    key: str
    store_root: str
    module: str
    stage_name: str
    instance: str
    dag: str
    mesh: MeshEntry | None
    meshes: list[MeshEntry]
    params: dict[str, Any]
    inputs: dict[str, Any]
    manifest_inputs: dict[str, Any]
    fields: dict[str, Any]
    code_modules: dict[str, str]
    seed: int
    cpus: int = 1  # threads the run may use (its slots; not part of the key)
    gpus: int = 0
    warm: bool = False
    force: bool = False
    pinned: bool = False
    echo_log: bool = False
    sys_path: list[str] = field(default_factory=list)


@dataclass
class RunResult:
    key: str
    outputs: dict[str, dict] | None
    computed: bool
    seconds: float = 0.0
    log: str = ""
    error: str | None = None
    manifest_mtime_ns: int = 0


_stores: dict[str, Store] = {}
_loaded: dict[str, str] = {}  # module name -> AST digest of the source it was loaded from


def _store(root: str) -> Store:
    if root not in _stores:
        _stores[root] = Store(root)
    return _stores[root]


def import_stage(spec: RunSpec) -> Stage:
    """Import the stage module. In a long-lived process (inline executor), project modules whose
    source changed since they were loaded are reloaded first, so the code that runs is the code
    the key fingerprinted."""
    stale = [m for rel, digest in spec.code_modules.items()
             if (m := module_name(rel)) in sys.modules and _loaded.get(m, digest) != digest]
    if stale and spec.module in sys.modules and spec.module not in stale:
        stale.append(spec.module)  # it may hold names imported from a reloaded module
    for name in sorted(stale, key=lambda m: m == spec.module):
        importlib.reload(sys.modules[name])
    mod = importlib.import_module(spec.module)
    found = getattr(mod, spec.stage_name, None)
    if not isinstance(found, Stage):
        found = next(v for v in vars(mod).values()
                     if isinstance(v, Stage) and v.name == spec.stage_name)
    return found


def _remember_loaded(spec: RunSpec) -> None:
    for rel, digest in spec.code_modules.items():
        if module_name(rel) in sys.modules:
            _loaded[module_name(rel)] = digest


_pinned: tuple[int, int] | None = None


def wait_passively() -> None:
    """Set PASSIVE_WAIT_ENV where the user has not set it. OpenMP reads it once, when torch or
    numpy loads it, so this runs before the first stage module is imported in a process."""
    for var, value in PASSIVE_WAIT_ENV.items():
        os.environ.setdefault(var, value)


def pin_threads(cpus: int) -> None:
    """Pin numpy/torch thread pools to the run's CPU slots (libraries loaded later read the
    environment; loaded ones are limited now). The count comes from the stage's declared cpus,
    --jobs and GLOSS_MACHINE_SLOTS, never from how busy the machine is: a run waits for all of
    its slots rather than starting with fewer."""
    global _pinned
    if _pinned == (cpus, len(sys.modules)):
        return
    for var in THREAD_ENV:
        os.environ[var] = str(cpus)
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(cpus)
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=cpus)
    _pinned = (cpus, len(sys.modules))


class _Redact(logging.Filter):
    def __init__(self, secrets: dict[str, str]):
        super().__init__()
        self.secrets = secrets

    def filter(self, record: logging.LogRecord) -> bool:
        if self.secrets:
            msg = record.getMessage()
            for value in self.secrets.values():
                msg = msg.replace(value, "***")
            record.msg, record.args = msg, ()
        return True


_versions_cache: tuple[int, dict[str, str]] = (0, {})


def _versions() -> dict[str, str]:
    """Versions of the Python and the packages loaded in this process."""
    global _versions_cache
    if _versions_cache[0] != len(sys.modules):
        out = {"python": platform.python_version()}
        for name in sorted({m.split(".")[0] for m in list(sys.modules)}):
            with warnings.catch_warnings():  # some packages deprecate __version__
                warnings.simplefilter("ignore")
                version = getattr(sys.modules.get(name), "__version__", None)
            if isinstance(version, str) and not name.startswith("_"):
                out[name] = version
        _versions_cache = (len(sys.modules), out)
    return _versions_cache[1]


def execute(spec: RunSpec) -> RunResult:
    wait_passively()
    for p in spec.sys_path:
        if p not in sys.path:
            sys.path.insert(0, p)
    store = _store(spec.store_root)
    lock = store.lock(spec.key)
    lock.acquire()
    try:
        if not spec.force:
            outputs = store.valid_outputs(spec.key)
            if outputs is not None:  # computed meanwhile by another process
                return RunResult(spec.key, outputs, computed=False,
                                 manifest_mtime_ns=store.manifest_path(spec.key).stat().st_mtime_ns)
        return _run(spec, store)
    finally:
        lock.release()


def _run(spec: RunSpec, store: Store) -> RunResult:
    stage = import_stage(spec)
    outdir = store.new_tmp(spec.key)
    outputs = {}
    for name, filename in stage.outputs.items():
        outputs[name] = outdir / filename.rstrip("/")
        if filename.endswith("/"):
            outputs[name].mkdir()
    scratch = store.scratch(spec.key)
    log_path = store.log_path(spec.key)
    log_path.parent.mkdir(parents=True, exist_ok=True)
    logger = logging.getLogger("gloss.run")  # one logger per process; handlers per run
    if logger.level != logging.INFO:
        logger.setLevel(logging.INFO)
        logger.propagate = False
    handler = logging.FileHandler(log_path, mode="w")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    logger.handlers = [handler]
    if spec.echo_log:
        echo = logging.StreamHandler(sys.stderr)
        tag = f"{spec.instance}@{spec.mesh.id if spec.mesh else '*'}"
        echo.setFormatter(logging.Formatter(f"[{tag}] %(message)s"))
        logger.addHandler(echo)
    secrets: dict[str, str] = {}
    for h in logger.handlers:
        h.addFilter(_Redact(secrets))
    where = f"stage {spec.instance!r}" + (f" for mesh {spec.mesh.id!r}" if spec.mesh else "")
    logger.info("%s: key %s", where, spec.key)
    params = dict(spec.params)
    for name in path_fields(stage.params):
        if params.get(name) is not None:
            params[name] = Path(params[name])
    ctx = Context(
        params=stage.params(**params), inputs=spec.inputs, outputs=outputs, mesh=spec.mesh,
        meshes=spec.meshes, seed=spec.seed, scratch_dir=scratch, log=logger, cpus=spec.cpus,
        _secrets=secrets, _progress_path=store.progress_path(spec.key),
    )
    start = time.time()
    pin_threads(spec.cpus)
    try:
        stage.fn(ctx)
        _remember_loaded(spec)
        _check_outputs(stage, outdir)
    except Exception as exc:  # report any stage failure with its traceback in the log
        logger.error("failed:\n%s", traceback.format_exc())
        handler.close()
        shutil.rmtree(outdir, ignore_errors=True)
        store.progress_path(spec.key).unlink(missing_ok=True)
        return RunResult(spec.key, None, computed=True, seconds=time.time() - start,
                         log=str(log_path), error=f"{type(exc).__name__}: {exc}")
    seconds = time.time() - start
    records = store.publish_outputs(outdir, stage.outputs)
    logger.info("published %d outputs in %.2f s", len(records), seconds)
    handler.close()
    # The work folder goes before the manifest is written: a run killed after its manifest is
    # restored, never started again, so nothing else would remove a folder left in tmp/.
    _remove_emptied(outdir)
    store.progress_path(spec.key).unlink(missing_ok=True)
    manifest = {
        "schema": SCHEMA, "key": spec.key, "stage": stage.name, "instance": spec.instance,
        "dag": spec.dag, "mesh": spec.mesh.id if spec.mesh else None,
        "fields": spec.fields, "code_modules": spec.code_modules,
        "inputs": spec.manifest_inputs, "outputs": records,
        "timings": {"started": start, "seconds": round(seconds, 6)},
        "versions": _versions(), "host": platform.node(), "pinned": spec.pinned,
        "log": str(log_path.relative_to(store.root)),
    }
    mtime = store.write_manifest(manifest)
    for record in records.values():
        store.record_producer(record["digest"], spec.key)
    if spec.pinned:
        store.set_pin(spec.key, f"made outside a DAG run by {spec.instance}")
    if scratch.exists():
        shutil.rmtree(scratch, ignore_errors=True)
    return RunResult(spec.key, records, computed=True, seconds=seconds, log=str(log_path),
                     manifest_mtime_ns=mtime)


def _remove_emptied(outdir: Path) -> None:
    """Remove the run folder, whose files publication moved away (folders may remain)."""
    try:
        outdir.rmdir()
    except OSError:
        shutil.rmtree(outdir, ignore_errors=True)


def _check_outputs(stage: Stage, outdir: Path) -> None:
    for name, filename in stage.outputs.items():
        path = outdir / filename.rstrip("/")
        if filename.endswith("/"):
            if not path.is_dir():
                raise RuntimeError(f"output {name!r}: the stage removed its folder {filename}")
        elif not path.is_file():
            raise RuntimeError(f"output {name!r}: the stage did not write {filename}; write it to "
                               f"ctx.outputs[{name!r}]")
    declared = {f.rstrip("/") for f in stage.outputs.values()}
    extra = sorted(p.name for p in outdir.iterdir() if p.name not in declared)
    if extra:
        raise RuntimeError(f"the stage wrote undeclared files {extra} next to its outputs; "
                           "declare them as outputs or write them into an output folder")
    for p in outdir.rglob("*"):
        if p.is_symlink():
            raise RuntimeError(f"output contains a symbolic link {p.relative_to(outdir)}; "
                               "write real files")


def read_progress(store: Store, key: str) -> dict | None:
    try:
        return json.loads(store.progress_path(key).read_text())
    except (OSError, ValueError):
        return None
