"""Sessions of `gloss serve`: a mesh of a DAG, its trained model and brush, and a history of
texture steps, each a pinned run of the store.

A session's history is a chain of fills: step i is the fill stage wired to the texture of step
i - 1 (step 0: the DAG's texture, `complete` when it has one, else none). Undo and redo move a
cursor along the chain; an operation after an undo drops the steps past the cursor. The history
(run keys and output records) is written atomically to `<store>/sessions/<id>/session.json`, and
face lists to `<store>/sessions/<id>/faces/<digest>.txt`, so a restarted server finds it again.

Every run (opening the session, a fill, a brush, an export) goes through `pipeline.runner.Runner`
as `gloss fill` does (`stages.apps.cli`), in the session's own spawned child process (`Worker`),
which stays warm between operations (the fill stage keeps its model loaded): a crash of a stage
cannot take the server down, and cancelling kills the child (the store publishes a run only once
it has succeeded, so nothing half-made is left; the next operation starts a new child).
Operations of one session run one at a time, in the order they were asked for; sessions run side
by side.

The views a brush from a view may read (`SessionManager.views`) are found by lineage of the DAG's
brush run: the partial textures and cameras it read, and the de-lit images (delight.delit_views)
the back-projection of those partial textures read; `faces_in_polygon` turns a region drawn on
such an image (a rectangle's corners or a lasso) into the faces its camera sees there
(`stages.geometry.picking`).

`SessionManager` has no web code: `emit(session_id, event)` is how it tells the server what
happens (events are JSON-ready dicts, see `Job.event`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import multiprocessing
import queue
import re
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from blake3 import blake3

from pipeline.display import QuietDisplay
from pipeline.store import Store, atomic_write

SESSION_RE = re.compile(r"^[0-9a-f]{32}$")
FORMAT = "gloss-serve-session"
VERSION = 1
POLL_S = 0.2  # how often a running job's pipe and progress files are read
PIN_NOTE = "gloss serve session "
WORKER_NOTE = "made outside a DAG run by serve_"  # pipeline/worker.py's note, our instances
KEEP_JOBS = 1000  # finished jobs a server remembers (GET .../jobs/ID)
MAX_WORKERS = 4  # warm worker processes at once (each holds its model in memory)
IDLE_S = 60.0  # a session's queue thread ends after this long without jobs
SPARE_IDLE_S = 2.0  # a spare worker starts once no job has run for this long
SPARE_NAME = "gloss-serve-spare"


@dataclass(frozen=True)
class Base:
    """The DAG instances a session takes its mesh, model, brush and first texture from (as the
    flags of `gloss fill` name them); `texture` None: no first texture."""

    mesh: str = "prepare_mesh"
    model: str = "train"
    model_mesh: str | None = None
    brush: str = "make_brush"
    texture: str | None = None


@dataclass
class Step:
    """One fill of the history, or one session brush: its stage parameters (JSON, `faces` a path
    in the session folder), the session brush a fill used (None: the DAG's), its run, and a
    brush's input wiring."""

    params: dict[str, Any]
    brush: str | None
    key: str
    outputs: dict[str, dict]  # output name -> store record
    wiring: dict[str, Any] | None = None  # a brush's inputs (instance specs, see chain_instances)


@dataclass
class Session:
    id: str
    dag: str  # absolute path of the DAG file
    mesh: str
    base: Base
    created: float
    opened: bool = False  # the DAG's runs the session needs are in the store
    faces: int = 0  # face count of the mesh (known once opened)
    base_outputs: dict[str, dict] = field(default_factory=dict)  # instance -> output records
    steps: list[Step] = field(default_factory=list)
    cursor: int = 0  # steps applied: the current texture is that of steps[cursor - 1]
    brushes: dict[str, Step] = field(default_factory=dict)  # session brushes by name
    exports: list[dict] = field(default_factory=list)  # {"cursor", "key", "files"}
    upload: str | None = None  # an uploaded mesh's file, relative to the store (None: the DAG's)

    def to_json(self) -> dict[str, Any]:
        data = dataclasses.asdict(self)
        return {"format": FORMAT, "version": VERSION, **data}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Session:
        if data.get("format") != FORMAT or data.get("version") != VERSION:
            raise ValueError(
                f"not a {FORMAT} v{VERSION} file (format {data.get('format')!r}, "
                f"version {data.get('version')!r})"
            )
        data = {k: v for k, v in data.items() if k not in ("format", "version")}
        data["base"] = Base(**data["base"])
        data["steps"] = [Step(**s) for s in data["steps"]]
        data["brushes"] = {k: Step(**s) for k, s in data["brushes"].items()}
        return cls(**data)

    def keys(self) -> set[str]:
        """Run keys the session needs (the store keeps them pinned)."""
        runs = [*self.steps, *self.brushes.values()]
        return (
            {s.key for s in runs}
            | {e["key"] for e in self.exports}
            | {r["key"] for r in self.base_outputs.values() if "key" in r}
        )

    def texture_record(self) -> dict | None:
        """Store record of the current texture folder (None: no texture yet)."""
        if self.cursor:
            return self.steps[self.cursor - 1].outputs["texture"]
        if self.base.texture is not None:
            return self.base_outputs.get(self.base.texture, {}).get("texture")
        return None

    def summary(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "mesh": self.mesh,
            "dag": Path(self.dag).name,
            "opened": self.opened,
            "faces": self.faces,
            "cursor": self.cursor,
            "steps": len(self.steps),
            "history": [
                {"key": s.key, "faces": _count_faces(s.params), "brush": s.brush}
                for s in self.steps
            ],
            "brushes": sorted(self.brushes),
            "texture": self.texture_record() is not None,
            "can_undo": self.cursor > 0,
            "can_redo": self.cursor < len(self.steps),
            "exports": [
                {"index": i, "cursor": e["cursor"], "files": sorted(e["files"])}
                for i, e in enumerate(self.exports)
            ],
        }


@dataclass(frozen=True)
class SessionView:
    """A back-projected view a session's brush from a view may read: its id, its de-lit image
    (albedo.png, 16-bit sRGB) and that image's size in pixels."""

    id: str
    image: Path
    width: int
    height: int

    def summary(self) -> dict[str, Any]:
        return {"id": self.id, "width": self.width, "height": self.height}


def _count_faces(params: dict[str, Any]) -> int:
    try:
        return len(Path(params["faces"]).read_text().split())
    except OSError:
        return 0


# --- the runs, in a child process ------------------------------------------------------------
def _wire_spec(instance: str, output: str, mesh: str | None = None) -> dict[str, Any]:
    return {"instance": instance, "output": output, "mesh": mesh}


def chain_instances(session: Session, upto: int) -> list[dict[str, Any]]:
    """Instance specs (JSON) of the session's brushes and of its fills 1..upto, each fill wired
    to the texture of the one before (the first to the base texture, or to none)."""
    base = session.base
    specs = [
        {
            "name": f"serve_brush_{name}",
            "stage": "make_brush",
            "params": b.params,
            "wiring": b.wiring or {},
        }
        for name, b in session.brushes.items()
    ]
    texture = None if base.texture is None else _wire_spec(base.texture, "texture")
    for i, step in enumerate(session.steps[:upto], start=1):
        specs.append(fill_spec(session, i, step.params, step.brush, texture))
        texture = _wire_spec(f"serve_fill_{i}", "texture")
    return specs


def fill_spec(
    session: Session, index: int, params: dict[str, Any], brush: str | None, texture: dict | None
) -> dict[str, Any]:
    base = session.base
    return {
        "name": f"serve_fill_{index}",
        "stage": "fill",
        "params": params,
        "wiring": {
            "mesh": _wire_spec(base.mesh, "mesh"),
            "model": _wire_spec(base.model, "model", base.model_mesh),
            "brush": _wire_spec(base.brush, "brush")
            if brush is None
            else _wire_spec(f"serve_brush_{brush}", "brush"),
            "texture": texture,
        },
    }


def serve_jobs(conn: Any) -> None:
    """Child process: run the jobs the server sends, one after another, until the pipe closes.
    The process stays warm between them (the fill stage keeps its model loaded)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C stops the server, which stops this
    # what a fill needs is imported beside the first job (a session's opening: restores, mostly
    # I/O), on the other core; a job that needs a module first waits on its import lock
    threading.Thread(target=_warm_up, name="gloss-warm-up", daemon=True).start()
    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):
            return
        run_job(job, conn)


def _warm_up() -> None:
    """Import the modules a fill runs with (torch, the model and the fill application: about
    2 s), so that an artist's first fill does not wait for them."""
    import importlib

    for module in ("torch", "stages.model.unet", "stages.apps.inpaint", "stages.apps.fill"):
        importlib.import_module(module)


def run_job(job: dict[str, Any], conn: Any) -> None:
    """Run `job["targets"]` of the DAG plus `job["instances"]` for one mesh as pinned runs;
    send ("keys", {node: key}) of the runs that will compute, and of each later run as it
    starts, then ("done", {instance: {"key", "outputs"}}) or ("error", message)."""
    try:
        conn.send(("done", _run(job, conn)))
    except Exception as exc:  # reported to the server; the worker goes on
        message = (
            str(exc)
            if isinstance(exc, LookupError | ValueError)
            else (f"{type(exc).__name__}: {exc}")
        )
        with contextlib.suppress(OSError):
            conn.send(("error", message))


class Worker:
    """A session's child process (spawned: no state of the server is inherited)."""

    def __init__(self, name: str):
        self.name = name
        self.process: Any = None
        self.conn: Any = None
        self.used = 0.0  # time.monotonic() of its last job

    def ready(self) -> Any:
        """The pipe to a running child (started when there is none)."""
        if self.process is None or not self.process.is_alive():
            self.stop()
            context = multiprocessing.get_context("spawn")
            self.conn, child = context.Pipe(duplex=True)
            process = context.Process(
                target=serve_jobs, args=(child,), daemon=True, name=self.name
            )
            process.start()
            child.close()
            self.process = process  # other threads only ever see a started child
        return self.conn

    def stop(self) -> None:
        """Kill the child (a cancelled run ends here; the next job starts a new one)."""
        if self.process is not None and self.process.is_alive():
            self.process.terminate()
            self.process.join(timeout=5)
            if self.process.is_alive():
                self.process.kill()
                self.process.join()
        if self.conn is not None:
            self.conn.close()
        self.process = self.conn = None


def _run(job: dict[str, Any], conn: Any) -> dict[str, Any]:
    from pipeline.context import MeshEntry
    from pipeline.dag import Instance, Wire, load_dag, load_stage
    from pipeline.executors import InlineExecutor
    from pipeline.runner import Runner

    dag = load_dag(job["dag"])
    mesh = job["mesh"]
    if job.get("upload"):  # an uploaded file: one more mesh of the DAG
        if mesh in dag.mesh_ids:
            raise LookupError(f"{Path(job['dag']).name} has a mesh {mesh!r} already")
        dag = dataclasses.replace(dag, meshes=[*dag.meshes, MeshEntry(mesh, Path(job["upload"]))],
                                  _params_cache={})
    instances = dict(dag.instances)
    for spec in job["instances"]:
        wiring = {
            name: None if w is None else Wire(w["instance"], w["output"], w.get("mesh"))
            for name, w in spec["wiring"].items()
        }
        for name, w in wiring.items():
            if w is not None and w.instance not in instances:
                raise LookupError(
                    f"{Path(job['dag']).name} has no instance {w.instance!r} to "
                    f"take the {name} from"
                )
        instances[spec["name"]] = Instance(
            spec["name"], load_stage("stages", spec["stage"]), spec["params"], wiring, meshes=[mesh]
        )
    dag = dataclasses.replace(dag, name=job["dag_name"], instances=instances, _params_cache={})
    display = _KeysAsTheyStart(conn)
    runner = Runner(
        dag,
        Store(job["store"]),
        InlineExecutor(),
        targets=job["targets"],
        meshes=[mesh],
        pinned=job["pinned"],
        display=display,
    )
    by_id = runner.plan.by_id()
    will_run = {
        s.node.id: s.node.key for s in runner.status() if s.state == "will-run" and s.node.key
    }
    display.send(will_run)
    summary = runner.run()
    if not summary.ok:
        failed = summary.failures[0] if summary.failures else None
        if failed is None:
            raise RuntimeError("the run did not finish (an upstream run was skipped)")
        raise RuntimeError(f"{failed.id} failed: {failed.error} (log: {failed.log})")
    result = {}
    for target in job["targets"]:
        node = by_id[f"{target}@{mesh}"]
        result[target] = {"key": node.key, "outputs": node.outputs}
    return result


class _KeysAsTheyStart(QuietDisplay):
    """Sends ("keys", {node: key}): those of the runs known to compute before the run starts,
    then each run's as it starts if not sent before (a run downstream of one that computes has
    no key until its inputs exist: an upload's training)."""

    def __init__(self, conn: Any):
        self.conn, self.sent = conn, {}

    def send(self, keys: dict[str, str]) -> None:
        self.sent.update(keys)
        self.conn.send(("keys", keys))

    def node_started(self, node: Any) -> None:
        if node.key and node.id not in self.sent:
            self.send({node.id: node.key})


# --- jobs and the manager ----------------------------------------------------------------------
class Cancelled(Exception):
    pass


@dataclass
class Job:
    """One operation a client asked for: `kind` open | fill | brush | export | undo | redo."""

    id: str
    session: str
    kind: str
    request: dict[str, Any]
    state: str = "queued"  # queued | running | done | failed | cancelled
    error: str | None = None
    result: dict[str, Any] | None = None
    progress: dict[str, Any] | None = None  # the last progress event's run, desc, done, total
    cancel: threading.Event = field(default_factory=threading.Event, repr=False)

    def event(self, **extra: Any) -> dict[str, Any]:
        return {
            "type": self.state,
            "job": self.id,
            "kind": self.kind,
            "session": self.session,
            **({"error": self.error} if self.error else {}),
            **({"result": self.result} if self.result else {}),
            **({"progress": self.progress} if self.progress else {}),
            **extra,
        }


class SessionManager:
    """The sessions of one store: their histories, their job queues and worker threads."""

    def __init__(
        self,
        store: Store | Path | str,
        dag_path: Path | str,
        base: Base,
        emit: Callable[[str, dict[str, Any]], None] | None = None,
        max_workers: int = MAX_WORKERS,
        spare: Worker | None = None,
    ):
        """`spare`: a worker started before the manager (`gloss serve` starts one first, so
        that it imports while the server does), kept as the spare."""
        if max_workers < 1:
            raise ValueError(f"max_workers must be at least 1, got {max_workers}")
        self.max_workers = max_workers
        self.store = store if isinstance(store, Store) else Store(store)
        self.dag_path = str(Path(dag_path).resolve())
        self.base = base
        self.emit = emit or (lambda sid, event: None)
        self.root = self.store.root / "sessions"
        self.sessions: dict[str, Session] = {}
        self.jobs: dict[str, Job] = {}
        self._queues: dict[str, queue.Queue[Job | None]] = {}
        self._threads: dict[str, threading.Thread] = {}
        self._workers: dict[str, Worker] = {}
        self._busy_workers: set[str] = set()  # sessions whose worker runs a job now
        self._spare = spare  # a started child for the next session's first job
        self._worker_free = threading.Condition()
        self._lock = threading.RLock()
        self._closing = False
        self._load()

    # persistence
    def _load(self) -> None:
        for path in sorted(self.root.glob("*/session.json")):
            try:
                session = Session.from_json(json.loads(path.read_text()))
            except (OSError, ValueError, TypeError, KeyError):
                continue  # a file of another version or hand-edited: left alone
            if session.id == path.parent.name and session.dag == self.dag_path:
                for step in [*session.steps, *session.brushes.values()]:
                    if step.params.get("faces") and not Path(step.params["faces"]).is_absolute():
                        step.params["faces"] = str(self.store.root / step.params["faces"])
                self.sessions[session.id] = session

    def save(self, session: Session) -> None:
        """Write the history atomically; face list paths relative to the store (it may move)."""
        data = session.to_json()
        for step in [*data["steps"], *data["brushes"].values()]:
            faces = Path(step["params"].get("faces") or "")
            if faces.is_absolute() and faces.is_relative_to(self.store.root):
                step["params"]["faces"] = str(faces.relative_to(self.store.root))
        atomic_write(
            self.root / session.id / "session.json", json.dumps(data, indent=1, sort_keys=True)
        )

    def get(self, sid: str) -> Session:
        """The session `sid`; KeyError when there is none (a malformed id included)."""
        if not SESSION_RE.match(sid) or sid not in self.sessions:
            raise KeyError(sid)
        return self.sessions[sid]

    def create(self, mesh: str, upload: Path | None = None) -> tuple[Session, Job]:
        """A session of a mesh of the DAG, or of an uploaded file (`stages.apps.uploads`) run
        as one more mesh of it, id `mesh`. With a model from another mesh (`model_mesh`), an
        upload's session trains nothing and starts untextured; otherwise opening it runs the
        DAG's stages on it, training included."""
        base = self.base
        if upload is not None:
            upload = str(Path(upload).resolve().relative_to(self.store.root.resolve()))
            if base.model_mesh is not None:
                base = dataclasses.replace(base, texture=None)
        session = Session(uuid.uuid4().hex, self.dag_path, mesh, base, time.time(),
                          upload=upload)
        with self._lock:
            self.sessions[session.id] = session
            self.save(session)
        return session, self.submit(session.id, "open", {})

    def delete(self, sid: str) -> None:
        session = self.get(sid)
        for job in list(self.jobs.values()):
            if job.session == sid:
                self.cancel(sid, job.id)
        with self._lock:
            del self.sessions[sid]
            (self.root / sid / "session.json").unlink(missing_ok=True)
        worker = self._workers.get(sid)
        if worker is not None and not self.busy(sid):  # a busy one stops when it is cancelled
            worker.stop()
        self._release(session.keys())

    def copy_texture(self, session: Session, folder: Path) -> Path:
        """A texture folder's albedo and alpha copied into a content-named folder of the
        session (a brush's `texture`: it stays while the session does, whatever becomes of
        the run that made it)."""
        import shutil

        digest = blake3((folder / "albedo.png").read_bytes()).hexdigest()[:32]
        path = self.root / session.id / "textures" / digest
        if not path.exists():
            tmp = path.with_name(f".{digest}.tmp")
            shutil.rmtree(tmp, ignore_errors=True)
            tmp.mkdir(parents=True)
            for name in ("albedo.png", "alpha.png"):
                shutil.copyfile(folder / name, tmp / name)
            tmp.rename(path)
        return path

    def write_faces(self, session: Session, faces: list[int]) -> Path:
        """The face list as a content-named file of the session folder (the fill's `faces`)."""
        text = " ".join(str(f) for f in faces) + "\n"
        path = self.root / session.id / "faces" / f"{blake3(text.encode()).hexdigest()[:32]}.txt"
        if not path.exists():
            atomic_write(path, text)
        return path

    # views
    def views(self, session: Session) -> dict[str, SessionView]:
        """The back-projected views of the session's mesh that have a de-lit image, by id, in
        the order backproject kept them: what a brush with source 'view' may read. LookupError
        (saying what the DAG lacks) when its brush reads no views, or they have no images."""
        if not session.opened:
            raise LookupError("the session is still opening: wait for its open job")
        brush = self._manifest(session.base_outputs[session.base.brush]["key"])
        partial, backproject = self._input(brush, "partial_textures")
        cameras, _ = self._input(brush, "cameras")
        if partial is None or cameras is None:
            raise LookupError(
                f"the DAG's brush instance {session.base.brush!r} reads no views "
                "(partial_textures and cameras): views need a DAG with backproject and "
                "sample_cameras"
            )
        images, _ = self._input(backproject, "delit_views")
        if images is None:
            raise LookupError(
                "the back-projection of the DAG's views read no de-lit view images "
                "(delight.delit_views): view images need a DAG with delight before backproject"
            )
        from PIL import Image

        found = {}
        for view in json.loads((partial / "index.json").read_text())["views"]:
            image = images / view / "albedo.png"
            if image.is_file():
                with Image.open(image) as opened:
                    width, height = opened.size
                found[view] = SessionView(view, image, width, height)
        return found

    def faces_in_polygon(self, session: Session, view: SessionView,
                         polygon: Sequence[Sequence[float]]) -> list[int]:
        """The faces of the session's working mesh that the camera of `view` sees inside
        `polygon` ((n, 2) points (x, y) in pixels of the view's image: a rectangle's corners or
        a lasso); ValueError for an outline off the image or one that sees no face, saying
        what to do."""
        from stages.apps.artifacts import read_camera
        from stages.geometry.picking import faces_in_polygon
        from stages.geometry.raycast import RayCaster
        from stages.io.mesh_artifact import load_prepared

        brush = self._manifest(session.base_outputs[session.base.brush]["key"])
        cameras, _ = self._input(brush, "cameras")
        mesh = load_prepared(self.store.output_path(
            session.base_outputs[session.base.mesh]["mesh"])).mesh
        faces = faces_in_polygon(mesh, read_camera(cameras, view.id), RayCaster(mesh), polygon,
                                 (view.width, view.height))
        if not len(faces):
            raise ValueError(
                f"view {view.id} sees no face of the mesh there, only background: draw the "
                "region over the object"
            )
        return [int(f) for f in faces]

    def _manifest(self, key: str) -> dict[str, Any]:
        manifest = self.store.read_manifest(key)
        if manifest is None:
            raise LookupError(f"run {key[:16]} is not in the store (removed by hand?): delete "
                              "this session and open a new one")
        return manifest

    def _input(self, manifest: dict[str, Any], name: str) -> tuple[Path | None, dict | None]:
        """(path, manifest of the run that made it) of input `name` of a run's manifest; (None,
        None) when the run had no such input (the run that made it is found by the output's
        digest when its own key was superseded and collected)."""
        entry = manifest.get("inputs", {}).get(name)
        if not entry or "digests" not in entry:
            return None, None
        (mesh, digest), = entry["digests"].items()
        producer = self.store.read_manifest(entry["keys"][mesh])
        if producer is None and self.store.producer_of(digest):
            producer = self.store.read_manifest(self.store.producer_of(digest))
        output = entry["source"].rsplit(".", 1)[1]
        if producer is None or producer["outputs"].get(output, {}).get("digest") != digest:
            raise LookupError(f"the run that made the {name} input is not in the store: "
                              "delete this session and open a new one")
        return self.store.output_path(producer["outputs"][output]), producer

    # pins
    def _pin(self, session: Session, keys: set[str]) -> None:
        """Pin the keys under this server's note (taking over the note the worker gives the
        session's own runs, so that `_release` may unpin them)."""
        pins = self.store.pins()
        for key in keys:
            note = pins.get(key)
            if note is None or note.startswith(WORKER_NOTE):
                self.store.set_pin(key, PIN_NOTE + session.id)

    def _release(self, keys: set[str]) -> None:
        """Unpin the keys no session needs any more (only pins this server set)."""
        with self._lock:
            needed = set().union(*(s.keys() for s in self.sessions.values()))
        pins = self.store.pins()
        for key in keys - needed:
            if pins.get(key, "").startswith(PIN_NOTE):
                self.store.set_pin(key, None)

    # jobs
    def submit(self, sid: str, kind: str, request: dict[str, Any]) -> Job:
        """Queue an operation of session `sid`; it runs after the ones asked for before it."""
        self.get(sid)
        job = Job(uuid.uuid4().hex[:16], sid, kind, request)
        with self._lock:
            self.jobs[job.id] = job
            self._queues.setdefault(sid, queue.Queue()).put(job)
            if sid not in self._threads:  # none yet, or it ended idle
                thread = threading.Thread(
                    target=self._work, args=(sid,), daemon=True, name=f"session-{sid[:8]}"
                )
                self._threads[sid] = thread
                thread.start()
        self.emit(sid, job.event(position=self._queues[sid].qsize()))
        return job

    def cancel(self, sid: str, job_id: str | None = None) -> list[Job]:
        """Cancel job `job_id` of the session, or the running and all queued ones."""
        jobs = [
            j
            for j in self.jobs.values()
            if j.session == sid
            and j.state in ("queued", "running")
            and (job_id is None or j.id == job_id)
        ]
        for job in jobs:
            job.cancel.set()
        return jobs

    def busy(self, sid: str) -> list[Job]:
        return [
            j for j in self.jobs.values() if j.session == sid and j.state in ("queued", "running")
        ]

    def start(self) -> None:
        """Keep a spare worker: a child started while the server is idle, which imports what
        a fill needs before any session asks, and becomes the next new session's worker (so an
        artist who fills at once after opening waits for no import). It counts against
        `max_workers` and starts only when there is room."""
        threading.Thread(target=self._keep_spare, name="gloss-spare", daemon=True).start()

    def _keep_spare(self) -> None:
        idle_since = time.monotonic() - SPARE_IDLE_S  # the server has just started: at once
        with self._worker_free:
            while not self._closing:
                if self._busy_workers:
                    idle_since = time.monotonic()
                elif (self._spare is None and time.monotonic() - idle_since >= SPARE_IDLE_S
                      and len(self._live_workers()) < self.max_workers):
                    self._spare = Worker(SPARE_NAME)
                    self._spare.ready()
                self._worker_free.wait(timeout=POLL_S)

    def _live_workers(self) -> set[str]:
        """Sessions holding a child (a busy one counts before its process starts), and the
        spare's place."""
        live = {s for s, w in self._workers.items() if w.process is not None}
        return live | self._busy_workers | ({""} if self._spare is not None else set())

    def close(self) -> None:
        """Cancel every job and stop the worker threads (the histories are already saved)."""
        self._closing = True
        for sid in list(self._queues):
            self.cancel(sid)
            self._queues[sid].put(None)
        for thread in list(self._threads.values()):
            thread.join(timeout=10)
        with self._worker_free:
            spare, self._spare = self._spare, None
        for worker in [*self._workers.values(), *([spare] if spare else [])]:
            worker.stop()

    def _work(self, sid: str) -> None:
        jobs = self._queues[sid]
        while True:
            try:
                job = jobs.get(timeout=IDLE_S)
            except queue.Empty:
                with self._lock:  # submit starts a new thread once this one is gone
                    if jobs.empty():
                        del self._threads[sid]
                        return
                continue
            if job is None:
                return
            if job.cancel.is_set():
                job.state = "cancelled"
                self.emit(sid, job.event())
                continue
            job.state = "running"
            self.emit(sid, job.event())
            try:
                job.result = self._do(job)
                job.state = "done"
            except Cancelled:
                job.state = "cancelled"
            except Exception as exc:  # a failed operation is reported; the server stays up
                job.state, job.error = "failed", str(exc) or type(exc).__name__
            self.emit(sid, job.event())
            self._prune()

    def _prune(self) -> None:
        """Forget the oldest finished jobs beyond KEEP_JOBS (their results are in the history)."""
        with self._lock:
            finished = [k for k, j in self.jobs.items() if j.state not in ("queued", "running")]
            for key in finished[: max(0, len(finished) - KEEP_JOBS)]:
                del self.jobs[key]

    def _do(self, job: Job) -> dict[str, Any]:
        session = self.sessions.get(job.session)
        if session is None:
            raise LookupError("the session was deleted")
        if job.kind != "open" and not session.opened:
            self._open(session, job)
        return getattr(self, f"_{job.kind}")(session, job)

    def _open(self, session: Session, job: Job) -> dict[str, Any]:
        if session.opened:
            return self.state(session)
        from stages.io.mesh_artifact import load_prepared

        base = session.base
        model = [] if session.upload and base.model_mesh else [base.model]  # no training
        targets = [base.mesh, *model, base.brush] + ([base.texture] if base.texture else [])
        done = self._run(session, job, targets, [])
        for name, run in done.items():
            session.base_outputs[name] = {**run["outputs"], "key": run["key"]}
        mesh = self.store.output_path(session.base_outputs[base.mesh]["mesh"])
        session.faces = len(load_prepared(mesh).mesh.faces)
        session.opened = True
        self._commit(session, set())
        return self.state(session)

    def _fill(self, session: Session, job: Job) -> dict[str, Any]:
        request = job.request
        if request.get("brush") is not None and request["brush"] not in session.brushes:
            raise LookupError(
                f"no brush {request['brush']!r} in this session; brushes: "
                f"{', '.join(sorted(session.brushes)) or 'none yet'}"
            )
        params = {
            **request.get("params", {}),
            "faces": str(self.write_faces(session, request["faces"])),
        }
        upto = session.cursor
        specs = chain_instances(session, upto)
        texture = (
            _wire_spec(f"serve_fill_{upto}", "texture")
            if upto
            else None
            if session.base.texture is None
            else _wire_spec(session.base.texture, "texture")
        )
        new = fill_spec(session, upto + 1, params, request.get("brush"), texture)
        run = self._run(session, job, [new["name"]], [*specs, new])[new["name"]]
        dropped = {s.key for s in session.steps[upto:]}
        session.steps = [
            *session.steps[:upto],
            Step(params, request.get("brush"), run["key"], run["outputs"]),
        ]
        session.cursor = upto + 1
        self._commit(session, dropped)
        return {"key": run["key"], **self.state(session)}

    def _brush(self, session: Session, job: Job) -> dict[str, Any]:
        """A brush from the faces of a view (make_brush's source 'view' with `faces`), wired as
        the DAG's brush instance is, or from the faces of the current texture (source 'mesh'
        with that texture copied into the session folder, so undo, later fills and gc leave
        the brush as it was made)."""
        from pipeline.dag import load_dag

        request = job.request
        dag = load_dag(self.dag_path)
        if request.get("source") == "texture":
            return self._brush_from_texture(session, job, dag)
        brush = dag.instances[session.base.brush]
        wiring = {}
        for name, w in brush.wiring.items():
            if name not in ("partial_textures", "cameras", "mesh") or w is None:
                continue
            if not hasattr(w, "instance") or w.instance not in dag.instances:
                continue  # the mesh source, or an optional input the DAG does not have
            wiring[name] = _wire_spec(w.instance, w.output, w.mesh)
        if "partial_textures" not in wiring or "cameras" not in wiring:
            raise LookupError(
                f"the DAG's brush instance {session.base.brush!r} has no views "
                "wired (partial_textures and cameras): a brush from a region of a "
                "view needs a DAG with backproject and sample_cameras"
            )
        params = {
            **dag.instances[session.base.brush].params,
            **request.get("params", {}),
            "source": "view",
            "faces": str(self.write_faces(session, request["faces"])),
        }
        params.pop("material", None)
        if request.get("view") is not None:
            params["view"] = request["view"]
        return self._make_brush(session, job, params, wiring)

    def _brush_from_texture(self, session: Session, job: Job, dag: Any) -> dict[str, Any]:
        texture = session.texture_record()
        if texture is None:
            raise LookupError("the session has no texture yet: fill some faces first, or make "
                              "the brush from a view (source 'view')")
        params = {
            **{k: v for k, v in dag.instances[session.base.brush].params.items()
               if k in ("patches", "resolution", "distance")},
            **job.request.get("params", {}),
            "source": "mesh",
            "texture": str(self.copy_texture(session, self.store.output_path(texture))),
            "faces": str(self.write_faces(session, job.request["faces"])),
        }
        return self._make_brush(session, job, params,
                                {"mesh": _wire_spec(session.base.mesh, "mesh")})

    def _make_brush(self, session: Session, job: Job, params: dict[str, Any],
                    wiring: dict[str, Any]) -> dict[str, Any]:
        name = job.request["name"]
        spec = {
            "name": f"serve_brush_{name}",
            "stage": "make_brush",
            "params": params,
            "wiring": wiring,
        }
        run = self._run(session, job, [spec["name"]], [spec])[spec["name"]]
        old = session.brushes.get(name)
        session.brushes[name] = Step(params, None, run["key"], run["outputs"], wiring)
        self._commit(session, {old.key} if old else set())
        return {"brush": name, "key": run["key"], **self.state(session)}

    def _export(self, session: Session, job: Job) -> dict[str, Any]:
        formats = list(job.request.get("formats", ["glb"]))
        specs = chain_instances(session, session.cursor)
        texture = (
            _wire_spec(f"serve_fill_{session.cursor}", "texture")
            if session.cursor
            else None
            if session.base.texture is None
            else _wire_spec(session.base.texture, "texture")
        )
        spec = {
            "name": "serve_export",
            "stage": "export",
            "params": {"formats": formats, "turntable_frames": 1, "name": session.mesh},
            "wiring": {"mesh": _wire_spec(session.base.mesh, "mesh"), "texture": texture},
        }
        run = self._run(session, job, ["serve_export"], [*specs, spec])["serve_export"]
        folder = self.store.output_path(run["outputs"]["asset"])
        files = {
            p.name: str(p.relative_to(self.store.root))
            for p in sorted(folder.iterdir())
            if p.is_file() and p.suffix in (".glb", ".usdz", ".usdc", ".obj", ".mtl")
        }
        session.exports.append({"cursor": session.cursor, "key": run["key"], "files": files})
        self._commit(session, set())
        return {"export": len(session.exports) - 1, "files": sorted(files), **self.state(session)}

    def _undo(self, session: Session, job: Job) -> dict[str, Any]:
        if session.cursor == 0:
            raise ValueError("nothing to undo")
        session.cursor -= 1
        self._commit(session, set())
        return self.state(session)

    def _redo(self, session: Session, job: Job) -> dict[str, Any]:
        if session.cursor >= len(session.steps):
            raise ValueError("nothing to redo")
        session.cursor += 1
        self._commit(session, set())
        return self.state(session)

    def _commit(self, session: Session, dropped: set[str]) -> None:
        """Pin the session's runs, save its history atomically, unpin what it dropped."""
        self._pin(session, session.keys())
        with self._lock:
            if session.id in self.sessions:
                self.save(session)
        self._release(dropped)

    def state(self, session: Session) -> dict[str, Any]:
        return {
            "session": session.summary(),
            "queue": [
                {"job": j.id, "kind": j.kind, "state": j.state} for j in self.busy(session.id)
            ],
        }

    def _run(
        self, session: Session, job: Job, targets: list[str], instances: list[dict[str, Any]]
    ) -> dict[str, Any]:
        """Run the targets in a child process, forwarding its progress; Cancelled when the job
        is cancelled (the child is killed)."""
        spec = {
            "dag": self.dag_path,
            "dag_name": f"{Path(self.dag_path).stem}-serve-{session.id[:8]}",
            "store": str(self.store.root),
            "mesh": session.mesh,
            "upload": str(self.store.root / session.upload) if session.upload else None,
            "targets": targets,
            "instances": instances,
            # the session's own runs are pinned as they are made; the DAG's runs that opening
            # a session makes are the DAG's (kept as this DAG record's latest runs, and pinned
            # under the session's note right after)
            "pinned": job.kind != "open",
        }
        worker = self._take_worker(session.id, job)
        done = False
        keys: dict[str, str] = {}
        seen: dict[str, str] = {}
        try:
            receive = worker.ready()
            receive.send(spec)
            while True:
                if job.cancel.is_set():
                    raise Cancelled
                message = None
                try:
                    if receive.poll(POLL_S):
                        message = receive.recv()
                except (EOFError, OSError):
                    code = worker.process.exitcode if worker.process else None
                    raise RuntimeError(
                        f"the run's process ended (exit code {code}) without a result"
                    ) from None
                if message is not None:
                    kind, payload = message
                    if kind == "keys":  # at the start, then each run's as it starts
                        keys = {**keys, **payload}
                        self.emit(session.id, job.event(type="runs", runs=keys))
                    elif kind == "done":
                        done = True
                        return payload
                    else:
                        done = True
                        raise RuntimeError(payload)
                for node, key in keys.items():
                    try:
                        text = self.store.progress_path(key).read_text()
                    except OSError:
                        continue
                    if seen.get(node) != text:
                        seen[node] = text
                        try:
                            progress = json.loads(text)
                        except ValueError:
                            continue
                        job.progress = {
                            "run": node,
                            **{k: progress.get(k) for k in ("desc", "done", "total", "left")},
                        }
                        self.emit(session.id, job.event(type="progress", **job.progress))
        finally:
            if not done:  # cancelled, or the child died: a fresh one for the next job
                worker.stop()
            with self._worker_free:
                self._busy_workers.discard(session.id)
                self._worker_free.notify_all()

    def _take_worker(self, sid: str, job: Job) -> Worker:
        """The session's worker, marked busy. At most `max_workers` children live at once: the
        least recently used idle one is stopped to make room, else this waits for one. A
        session without a child takes the spare (`start`) when there is one."""
        with self._worker_free:
            while True:
                if job.cancel.is_set():
                    raise Cancelled
                live = self._live_workers()
                if sid in live:
                    break
                if self._spare is not None:
                    self._workers[sid], self._spare = self._spare, None
                    break
                if len(live) < self.max_workers:
                    break
                idle = [s for s in live if s not in self._busy_workers]
                if idle:
                    lru = min(idle, key=lambda s: self._workers[s].used)
                    self._workers[lru].stop()
                    break
                self._worker_free.wait(timeout=POLL_S)
            worker = self._workers.setdefault(sid, Worker(f"gloss-serve-{sid[:8]}"))
            worker.used = time.monotonic()
            self._busy_workers.add(sid)
            return worker
