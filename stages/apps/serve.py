"""`gloss serve`: a local HTTP + WebSocket server for interactive texturing over a DAG's runs.

    gloss serve --dag DAG [--store PATH] [--host 127.0.0.1] [--port 8765] [--max-workers 4]
                [--mesh-instance I] [--model I] [--model-mesh ID] [--brush I] [--texture I|none]

A session holds one mesh of the DAG, the DAG's trained model and brush, and a history of
texture steps (`stages.apps.sessions`): every fill, brush and export is a pinned run of the
store, the same fill stage `gloss fill` runs, and the history survives a restart. `GET /`
serves the page (stages/apps/web/, three.js from npm under .node/).

HTTP (JSON bodies; errors are {"error": message, "field": dotted name or null}):

    GET    /api/health                          {"ok": true}
    GET    /api/meshes                          the DAG's mesh ids
    GET    /api/sessions                        the sessions of this store and DAG
    POST   /api/uploads?name=FILE.obj           a mesh file as the body -> 201, {"upload": ...}
    POST   /api/sessions                        {"mesh": ID} or {"upload": DIGEST} -> 201, the
                                                session; opens it
    GET    /api/sessions/{id}                   history, cursor, brushes, exports, queue
    DELETE /api/sessions/{id}                   cancel its jobs, unpin its runs
    POST   /api/sessions/{id}/fill              {"faces": [int], "brush": NAME?, "params": {}}
    POST   /api/sessions/{id}/brush             {"name": NAME, "faces": [int], "view": ID?,
                                                 "source": "view" | "texture"}, or
                                                {"name": NAME, "view": ID, "rect": [x0, y0, x1,
                                                 y1]} or "lasso": [[x, y], ...]: the faces the
                                                 view sees in a rectangle or an outline on
                                                 its image
    GET    /api/sessions/{id}/views             the views a brush from a view may read
    GET    /api/sessions/{id}/views/{view}/image.png   a view's de-lit image (16-bit sRGB)
    POST   /api/sessions/{id}/export            {"formats": ["glb" | "usdz"]}
    POST   /api/sessions/{id}/undo | /redo      queued like the others
    POST   /api/sessions/{id}/cancel            {"job": ID?}: that job, or all of the session's
    GET    /api/sessions/{id}/jobs/{job}        a job's state, its last progress and its result
    GET    /api/sessions/{id}/texture.png       the current albedo (16-bit sRGB PNG)
    GET    /api/sessions/{id}/alpha.png         texels a run reached (255) in it
    GET    /api/sessions/{id}/mesh.json         the working mesh the face indices refer to
    GET    /api/sessions/{id}/exports/{n}/{file} a file of export n
    WS     /api/sessions/{id}/events            job events; takes the same operations as
                                                {"type": "fill", ...}, and {"type": "ping"}

Operations answer 202 with the job; a session runs one at a time, in order. Safety: the server
binds to 127.0.0.1 by default and then answers loopback Host names only; any other address needs
the token printed at start, sent as `Authorization: Bearer TOKEN` (or `?token=TOKEN`), compared
in constant time; a browser request from another origin is refused. Bodies over `max_body`
bytes are refused (413); no request names a path of the machine.

The command itself is `stages.apps.serve_command` (so that other commands do not import FastAPI).
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import ipaddress
import json
import re
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import FastAPI, Request, WebSocket, WebSocketDisconnect
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError, model_validator
from starlette.exceptions import HTTPException as StarletteHTTPException

from stages.apps.sessions import MAX_WORKERS, Base, Job, Session, SessionManager, SessionView
from stages.apps.uploads import UploadError, read_upload, store_upload

WEB = Path(__file__).with_name("web")  # the page: index.html, app.js
THREE_DIR = Path(__file__).resolve().parents[2] / ".node" / "node_modules" / "three"
MAX_BODY = 4 * 2**20  # bytes of one request body or WebSocket message
MAX_UPLOAD = 64 * 2**20  # bytes of one uploaded mesh (POST /api/uploads)
UPLOADS = "/api/uploads"
MAX_FACES = 2_000_000  # face indices of one selection
MAX_LASSO = 4096  # points of one lasso on a view image (the page thins a longer one)
NAME = r"^[A-Za-z0-9][A-Za-z0-9_-]{0,39}$"
FILE_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,127}$")
FILL_PATH_PARAMS = {"faces", "uv_mask", "vgg_weights"}  # chosen by the server, never a client
BRUSH_PARAMS = {"patches", "distance", "min_known"}


# --- requests ----------------------------------------------------------------------------------
class _Request(BaseModel):
    model_config = ConfigDict(extra="forbid")


Faces = Annotated[list[Annotated[int, Field(ge=0)]], Field(min_length=1, max_length=MAX_FACES)]
Number = Annotated[float, Field(allow_inf_nan=False)]
Rect = Annotated[list[Number], Field(min_length=4, max_length=4)]
Lasso = Annotated[
    list[Annotated[list[Number], Field(min_length=2, max_length=2)]],
    Field(min_length=3, max_length=MAX_LASSO),
]


class CreateSession(_Request):
    mesh: str | None = Field(None, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,199}$")
    upload: str | None = Field(None, pattern=r"^[0-9a-f]{32}$", description="POST /api/uploads")


class Fill(_Request):
    type: Literal["fill"] = "fill"
    faces: Faces = Field(description="face indices to fill")
    brush: str | None = Field(None, pattern=NAME, description="a session brush (default: DAG's)")
    params: dict[str, Any] = Field(default_factory=dict, description="other fill parameters")


class Brush(_Request):
    type: Literal["brush"] = "brush"
    name: str = Field(pattern=NAME)
    faces: Faces | None = Field(None, description="faces whose texture the brush samples")
    rect: Rect | None = Field(
        None, description="or [x0, y0, x1, y1] in pixels of the view's image: the faces its "
        "camera sees there")
    lasso: Lasso | None = Field(
        None, description="or [[x, y], ...] (3 to 4096 points) in pixels of the view's image, "
        "a closed outline: the faces its camera sees inside")
    source: Literal["view", "texture"] = Field(
        "view", description="the faces as a view sees them, or in the session's current texture")
    view: str | None = Field(None, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,99}$")
    params: dict[str, Any] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _view_of_a_view(self) -> Brush:
        if self.source == "texture" and self.view is not None:
            raise ValueError("view: a brush from the current texture reads no view; leave it "
                             "out or use source 'view'")
        return self


class Export(_Request):
    type: Literal["export"] = "export"
    formats: list[Literal["glb", "usdz"]] = Field(
        default_factory=lambda: ["glb"], min_length=1, max_length=2
    )


class Undo(_Request):
    type: Literal["undo"] = "undo"


class Redo(_Request):
    type: Literal["redo"] = "redo"


class Cancel(_Request):
    type: Literal["cancel"] = "cancel"
    job: str | None = Field(None, pattern=r"^[0-9a-f]{16}$")


class Ping(_Request):
    type: Literal["ping"] = "ping"


Message = Annotated[
    Fill | Brush | Export | Undo | Redo | Cancel | Ping, Field(discriminator="type")
]
MESSAGE = TypeAdapter(Message)


class RequestError(Exception):
    """A request the server refuses: HTTP `status`, a message and the field it is about."""

    def __init__(self, status: int, message: str, field: str | None = None):
        super().__init__(message)
        self.status, self.message, self.field = status, message, field

    def body(self) -> dict[str, Any]:
        return {"error": self.message, "field": self.field}


def validation_error(exc: ValidationError | Any, drop: tuple[str, ...] = ("body",)) -> RequestError:
    """The first error of a pydantic validation, naming its field ('faces.3')."""
    err = exc.errors()[0]
    loc = [str(x) for x in err.get("loc", ()) if str(x) not in drop]
    if err.get("type") == "json_invalid":
        return RequestError(
            400, f"invalid JSON: {err.get('ctx', {}).get('error', err['msg'])}", None
        )
    if isinstance(err.get("input"), bytes):  # a body FastAPI did not decode as JSON
        return RequestError(
            400,
            "the body is not JSON: send a JSON object with 'Content-Type: application/json'",
            None,
        )
    field = ".".join(loc) or None
    got = repr(err.get("input"))
    got = got if len(got) <= 60 else got[:57] + "..."
    what = f"{field}: " if field else ""
    return RequestError(422, f"{what}{err['msg']} (got {got})", field)


# --- the app -----------------------------------------------------------------------------------
LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")


def _hostname(host: str) -> str:
    """'127.0.0.1:8765' -> '127.0.0.1', '[::1]:8765' -> '::1'."""
    if host.startswith("["):
        return host[1:].split("]", 1)[0]
    return host.rsplit(":", 1)[0] if host.count(":") == 1 else host


def three_folder() -> Path | None:
    """three.js as `make setup` installs it from npm (.node/ of the project), or None."""
    return THREE_DIR if (THREE_DIR / "build" / "three.module.js").is_file() else None


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class Guard:
    """ASGI middleware, before any route runs: the Host (on a loopback bind, only a loopback
    name: no DNS rebinding), the Origin (when a browser sends one, it must be the server's own:
    no other web page may drive the server), the token (when one is set) and the body size."""

    def __init__(self, app: Any, token: str | None, max_body: int, max_upload: int):
        self.app, self.token = app, token
        self.max_body, self.max_upload = max_body, max_upload

    def _limit(self, scope: dict) -> int:
        return self.max_upload if scope.get("path") == UPLOADS else self.max_body

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        headers = dict(scope.get("headers") or [])
        refusal = self._refusal(scope, headers)
        if refusal is not None:
            status, message, field = refusal
            if scope["type"] == "websocket":
                await send({"type": "websocket.close", "code": 4000 + status})
                return None
            return await _send_json(send, status, {"error": message, "field": field})
        if scope["type"] == "http" and b"content-length" not in headers:
            receive = await self._buffered(receive, self._limit(scope))
            if receive is None:
                error = {"error": f"request body over {self._limit(scope)} bytes", "field": None}
                return await _send_json(send, 413, error)
        return await self.app(scope, receive, send)

    def _refusal(self, scope: dict, headers: dict) -> tuple[int, str, str | None] | None:
        host = headers.get(b"host", b"").decode("latin-1")
        if self.token is None and _hostname(host) not in LOOPBACK_NAMES:
            return 403, f"Host {host[:60]!r} refused: this server answers loopback names only", None
        origin = headers.get(b"origin")
        if origin is not None and origin.decode("latin-1").split("://", 1)[-1] != host:
            return 403, "cross-origin request refused: use the page this server serves", None
        public = scope["type"] == "http" and (
            scope["path"] == "/" or scope["path"].startswith("/static/")
        )  # the page and three.js hold no data; the page sends the token
        if self.token is not None and not public and not self._authorised(scope):
            return (
                401,
                (
                    "missing or wrong token: send 'Authorization: Bearer TOKEN' (printed "
                    "by gloss serve at start)"
                ),
                "token",
            )
        length, limit = headers.get(b"content-length"), self._limit(scope)
        if length is not None and (not length.isdigit() or int(length) > limit):
            return 413, f"request body over {limit} bytes", None
        return None

    def _authorised(self, scope: dict) -> bool:
        headers = dict(scope.get("headers") or [])
        given = headers.get(b"authorization", b"").decode("latin-1")
        given = given[7:] if given.startswith("Bearer ") else ""
        if not given:  # the page's WebSocket and image URLs carry it as ?token=
            from urllib.parse import parse_qs

            query = parse_qs(scope.get("query_string", b"").decode("latin-1"))
            given = (query.get("token") or [""])[0]
        return hmac.compare_digest(given.encode(), self.token.encode())

    async def _buffered(self, receive: Any, limit: int) -> Any:
        """A body sent without a length (chunked), read here up to `limit` bytes: a receive
        that replays it, or None when it is too large (or the client left)."""
        body, more = b"", True
        while more:
            message = await receive()
            if message["type"] != "http.request":
                return None
            body += message.get("body", b"")
            more = message.get("more_body", False)
            if len(body) > limit:
                return None
        replayed = False

        async def replay() -> dict:
            nonlocal replayed
            if replayed:
                return await receive()
            replayed = True
            return {"type": "http.request", "body": body, "more_body": False}

        return replay


async def _send_json(send: Any, status: int, body: dict) -> None:
    data = json.dumps(body).encode()
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [
                (b"content-type", b"application/json"),
                (b"content-length", str(len(data)).encode()),
            ],
        }
    )
    await send({"type": "http.response.body", "body": data})


def create_app(
    store: str | Path,
    dag: str | Path,
    base: Base | None = None,
    *,
    token: str | None = None,
    max_body: int = MAX_BODY,
    max_upload: int = MAX_UPLOAD,
    max_workers: int = MAX_WORKERS,
    upload_seconds: float | None = None,
    spare: Any = None,
) -> Any:
    """The FastAPI app over `store` and the DAG file `dag`; `token` None: no token needed
    (a loopback bind); `spare` a started `sessions.Worker` to keep as the spare."""
    from pipeline.dag import load_dag

    dag_file = load_dag(dag)
    if base is None:
        base = Base(texture="complete" if "complete" in dag_file.instances else None)
    for what, name in (
        ("mesh", base.mesh),
        ("model", base.model),
        ("brush", base.brush),
        ("texture", base.texture),
    ):
        if name is not None and name not in dag_file.instances:
            hint = (
                " or add one to the DAG, e.g. `make_brush: {params: {source: view, resolution: "
                "32}}` (resolution: the model's patch size)"
                if what == "brush"
                else ""
            )
            raise LookupError(
                f"{Path(dag).name} has no instance {name!r} to take the {what} "
                f"from; name one with --{'mesh-instance' if what == 'mesh' else what}{hint}"
            )
    subscribers: dict[str, set[asyncio.Queue]] = {}
    loop: asyncio.AbstractEventLoop | None = None

    def emit(sid: str, event: dict[str, Any]) -> None:
        if loop is None or loop.is_closed():
            return
        for q in list(subscribers.get(sid, ())):
            with contextlib.suppress(RuntimeError):  # the loop closed meanwhile (shutdown)
                loop.call_soon_threadsafe(q.put_nowait, event)

    manager = SessionManager(store, dag, base, emit, max_workers=max_workers, spare=spare)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        nonlocal loop
        loop = asyncio.get_running_loop()
        manager.start()
        yield
        await asyncio.get_running_loop().run_in_executor(None, manager.close)

    app = FastAPI(
        title="gloss serve", lifespan=lifespan, docs_url=None, redoc_url=None, openapi_url=None
    )
    app.state.manager = manager

    @app.exception_handler(RequestError)
    async def _refused(request: Request, exc: RequestError) -> JSONResponse:
        return JSONResponse(exc.body(), status_code=exc.status)

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        err = validation_error(exc, drop=("body", "path", "query"))
        return JSONResponse(err.body(), status_code=err.status)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        return JSONResponse({"error": str(exc.detail), "field": None}, status_code=exc.status_code)

    @app.exception_handler(Exception)
    async def _crashed(request: Request, exc: Exception) -> JSONResponse:
        return JSONResponse(
            {"error": f"internal error: {type(exc).__name__}: {exc}", "field": None},
            status_code=500,
        )

    def session_of(sid: str):
        try:
            return manager.get(sid)
        except KeyError:
            shown = sid if len(sid) <= 40 else sid[:37] + "..."
            raise RequestError(404, f"no session {shown!r}", "session") from None

    def operation(sid: str, message: BaseModel) -> Job:
        """Check an operation against the session and queue it."""
        session = session_of(sid)
        if isinstance(message, Cancel):
            raise AssertionError("cancel is not queued")
        request = message.model_dump(exclude={"type", "rect", "lasso"})
        if isinstance(message, Brush):
            request["faces"] = brush_faces(session, message)
        if isinstance(message, Fill | Brush):
            faces = request["faces"]
            if session.opened and max(faces) >= session.faces:
                i = next(i for i, f in enumerate(faces) if f >= session.faces)
                raise RequestError(
                    422,
                    f"faces.{i}: face {faces[i]} out of range (the "
                    f"mesh has {session.faces} faces)",
                    f"faces.{i}",
                )
            request["params"] = (_fill_params if isinstance(message, Fill) else _brush_params)(
                message.params
            )
        return manager.submit(sid, message.type, request)

    def brush_faces(session: Session, message: Brush) -> list[int]:
        """A brush's faces: those it lists, or those its view's camera sees inside the region
        it draws on the view's image (a rectangle or a lasso; ray cast over its pixels)."""
        regions = [name for name in ("rect", "lasso") if getattr(message, name) is not None]
        given = ["faces"] * (message.faces is not None) + regions
        if len(given) > 1:
            both = " and ".join(given)
            raise RequestError(422, f"{given[-1]}: give one of faces, rect (a rectangle on a "
                               f"view image) or lasso (an outline on it), not {both}", given[-1])
        if message.faces is not None:
            return message.faces
        if not regions:
            raise RequestError(422, "faces: give faces (face indices of mesh.json), or view "
                               "and rect (a rectangle on that view's image) or lasso (an "
                               "outline on it)", "faces")
        region = regions[0]
        if message.source == "texture":
            raise RequestError(422, f"{region}: a region is drawn on a view image; a brush "
                               "from the current texture takes faces", region)
        if message.view is None:
            raise RequestError(422, f"view: name the view the {region} is drawn on (an id "
                               f"GET /api/sessions/{session.id}/views lists)", "view")
        from stages.geometry.picking import rect_polygon

        view = view_of(session, message.view, 422)
        try:
            polygon = rect_polygon(message.rect) if region == "rect" else message.lasso
            return manager.faces_in_polygon(session, view, polygon)
        except ValueError as exc:
            raise RequestError(422, f"{region}: {exc}", region) from None

    def view_of(session: Session, view: str, status: int) -> SessionView:
        """A view of the session with its image, or a RequestError naming the field."""
        try:
            views = manager.views(session)
        except LookupError as exc:
            raise RequestError(409, str(exc), "view") from None
        if view not in views:
            shown = view if len(view) <= 40 else view[:37] + "..."
            raise RequestError(
                status,
                f"view: no view {shown!r} with an image in this session; views: "
                f"{', '.join(views) or 'none'}",
                "view",
            )
        return views[view]

    @app.get("/")
    async def page() -> FileResponse:
        return FileResponse(WEB / "index.html", media_type="text/html")

    @app.get("/static/app.js")
    async def script() -> FileResponse:
        return FileResponse(WEB / "app.js", media_type="text/javascript")

    three = three_folder()
    if three is not None:
        app.mount("/static/three", StaticFiles(directory=three), name="three")
    else:

        @app.get("/static/three/{path:path}")
        async def no_three(path: str) -> JSONResponse:
            return JSONResponse(
                {
                    "error": "three.js is not installed: run make setup (npm "
                    f"install three into {THREE_DIR})",
                    "field": None,
                },
                404,
            )

    @app.get("/api/health")
    async def health() -> dict:
        return {"ok": True}

    @app.get("/api/meshes")
    async def meshes() -> dict:
        return {"meshes": dag_file.mesh_ids}

    @app.get("/api/sessions")
    async def sessions() -> dict:
        return {"sessions": [s.summary() for s in manager.sessions.values()]}

    @app.post("/api/sessions", status_code=201)
    def create(body: CreateSession) -> dict:
        if (body.mesh is None) == (body.upload is None):
            raise RequestError(422, "give either mesh (an id of the DAG's) or upload (the "
                               "digest POST /api/uploads returned)", "mesh")
        if body.upload is not None:
            try:
                upload = read_upload(manager.store.root / "uploads", body.upload)
            except KeyError:
                raise RequestError(404, f"no upload {body.upload!r}: POST the mesh file to "
                                   f"{UPLOADS} first", "upload") from None
            session, job = manager.create(upload.mesh_id, upload.path)
        elif body.mesh not in dag_file.mesh_ids:
            raise RequestError(404, f"no mesh {body.mesh!r} in {Path(dag).name}", "mesh")
        else:
            session, job = manager.create(body.mesh)
        return {"job": job.id, **manager.state(session)}

    @app.post(UPLOADS, status_code=201)
    async def upload(request: Request, name: str) -> dict:
        """A mesh file as the raw body (`?name=FILE.obj`), stored in the store and parsed in a
        child process with time and memory limits before any session may use it."""
        data = await request.body()
        limits = {} if upload_seconds is None else {"seconds": upload_seconds}
        try:
            stored = await asyncio.get_running_loop().run_in_executor(
                None, lambda: store_upload(manager.store.root / "uploads", name, data, **limits))
        except UploadError as exc:
            field = "name" if str(exc).startswith("name ") else "body"
            raise RequestError(422, str(exc), field) from None
        return stored.summary()

    @app.get("/api/sessions/{sid}")
    async def state(sid: str) -> dict:
        return manager.state(session_of(sid))

    @app.delete("/api/sessions/{sid}")
    def delete(sid: str) -> dict:
        session_of(sid)
        manager.delete(sid)
        return {"deleted": sid}

    def _job_reply(job: Job) -> JSONResponse:
        return JSONResponse({"job": job.id, "kind": job.kind, "state": job.state}, 202)

    @app.post("/api/sessions/{sid}/fill")
    async def fill(sid: str, body: Fill) -> JSONResponse:
        return _job_reply(operation(sid, body))

    @app.post("/api/sessions/{sid}/brush")
    def brush(sid: str, body: Brush) -> JSONResponse:
        """A plain function: a rectangle or lasso is ray cast in FastAPI's thread pool, not the
        loop."""
        return _job_reply(operation(sid, body))

    @app.post("/api/sessions/{sid}/export")
    async def export(sid: str, body: Export | None = None) -> JSONResponse:
        return _job_reply(operation(sid, body or Export()))

    @app.post("/api/sessions/{sid}/undo")
    async def undo(sid: str) -> JSONResponse:
        return _job_reply(operation(sid, Undo()))

    @app.post("/api/sessions/{sid}/redo")
    async def redo(sid: str) -> JSONResponse:
        return _job_reply(operation(sid, Redo()))

    @app.post("/api/sessions/{sid}/cancel")
    async def cancel(sid: str, body: Cancel | None = None) -> dict:
        session_of(sid)
        jobs = manager.cancel(sid, body.job if body else None)
        return {"cancelled": [j.id for j in jobs]}

    @app.get("/api/sessions/{sid}/jobs/{job_id}")
    async def job(sid: str, job_id: str) -> dict:
        session_of(sid)
        found = manager.jobs.get(job_id)
        if found is None or found.session != sid:
            raise RequestError(404, f"no job {job_id[:40]!r} in this session", "job")
        return found.event(state=found.state)

    @app.get("/api/sessions/{sid}/mesh.json")
    def mesh(sid: str) -> dict:
        """The working mesh the face indices of fills refer to (vertices, faces, uv); a plain
        function, so FastAPI runs it in its thread pool, not in the event loop (as for create
        and delete, which write files)."""
        session = session_of(sid)
        if not session.opened:
            raise RequestError(409, "the session is still opening: wait for its open job")
        from stages.io.mesh_artifact import load_prepared

        record = session.base_outputs[session.base.mesh]["mesh"]
        working = load_prepared(manager.store.output_path(record)).mesh
        return {
            "vertices": working.vertices.astype("float32").tolist(),
            "faces": working.faces.tolist(),
            "uv": working.uv.astype("float32").tolist(),
        }

    @app.get("/api/sessions/{sid}/views")
    def views(sid: str) -> dict:
        """The back-projected views of the session's mesh a brush from a view may read, with
        the size of their images (the pixels a brush's rect or lasso is in)."""
        session = session_of(sid)
        try:
            found = manager.views(session)
        except LookupError as exc:
            raise RequestError(409, str(exc)) from None
        return {"views": [v.summary() for v in found.values()]}

    @app.get("/api/sessions/{sid}/views/{view}/image.png")
    def view_image(sid: str, view: str) -> FileResponse:
        """A view's de-lit image (what back-projection made its partial texture from)."""
        path = view_of(session_of(sid), view, 404).image.resolve()
        if not path.is_relative_to(manager.store.root.resolve()):
            raise RequestError(403, "refused: the file is outside the store", "view")
        return FileResponse(path, media_type="image/png")

    @app.get("/api/sessions/{sid}/texture.png")
    async def texture(sid: str) -> FileResponse:
        record = session_of(sid).texture_record()
        if record is None:
            raise RequestError(404, "the session has no texture yet: fill some faces first")
        return FileResponse(
            manager.store.output_path(record) / "albedo.png", media_type="image/png"
        )

    @app.get("/api/sessions/{sid}/alpha.png")
    async def alpha(sid: str) -> FileResponse:
        """Which texels of the current texture a run reached (8-bit, 255 = reached)."""
        record = session_of(sid).texture_record()
        if record is None:
            raise RequestError(404, "the session has no texture yet: fill some faces first")
        return FileResponse(manager.store.output_path(record) / "alpha.png", media_type="image/png")

    @app.get("/api/sessions/{sid}/exports/{index}/{name}")
    async def download(sid: str, index: int, name: str) -> FileResponse:
        session = session_of(sid)
        if not 0 <= index < len(session.exports):
            raise RequestError(404, f"no export {index}: run export first", "index")
        files = session.exports[index]["files"]
        if not FILE_RE.match(name) or name not in files:
            raise RequestError(
                404,
                f"export {index} has no file {name[:60]!r}; files: {', '.join(sorted(files))}",
                "name",
            )
        path = (manager.store.root / files[name]).resolve()
        if not path.is_relative_to(manager.store.root.resolve()):
            raise RequestError(403, "refused: the file is outside the store", "name")
        return FileResponse(path, filename=name)

    @app.websocket("/api/sessions/{sid}/events")
    async def events(websocket: WebSocket, sid: str) -> None:
        await websocket.accept()
        try:
            session_of(sid)
        except RequestError as exc:
            await websocket.send_json({"type": "error", **exc.body()})
            await websocket.close(code=4404)
            return
        q: asyncio.Queue = asyncio.Queue()
        subscribers.setdefault(sid, set()).add(q)
        receiving = asyncio.ensure_future(_receive(websocket))
        sending = asyncio.ensure_future(q.get())
        try:
            await websocket.send_json({"type": "state", **manager.state(manager.get(sid))})
            while True:
                done, _ = await asyncio.wait(
                    {receiving, sending}, return_when=asyncio.FIRST_COMPLETED
                )
                if sending in done:
                    await websocket.send_json(sending.result())
                    sending = asyncio.ensure_future(q.get())
                if receiving in done:  # answered in a thread: a brush's region is ray cast
                    reply = await asyncio.get_running_loop().run_in_executor(
                        None, _ws_reply, sid, receiving.result())
                    await websocket.send_json(reply)
                    receiving = asyncio.ensure_future(_receive(websocket))
        except Exception:  # the client went away (however the server says so)
            pass
        finally:
            receiving.cancel()
            sending.cancel()
            subscribers.get(sid, set()).discard(q)

    def _ws_reply(sid: str, text: str | None) -> dict[str, Any]:
        """The answer to one WebSocket message (None: a binary one); never raises."""
        try:
            if text is None:
                raise RequestError(400, "send messages as JSON text frames, not binary")
            if len(text) > max_body:
                raise RequestError(413, f"message over {max_body} bytes")
            try:
                message = MESSAGE.validate_json(text)
            except ValidationError as exc:
                raise validation_error(exc, drop=()) from None
            if isinstance(message, Ping):
                return {"type": "pong"}
            if isinstance(message, Cancel):
                return {
                    "type": "cancelling",
                    "jobs": [j.id for j in manager.cancel(sid, message.job)],
                }
            job = operation(sid, message)
            return {"type": "accepted", "job": job.id, "kind": job.kind}
        except RequestError as exc:
            return {"type": "error", "status": exc.status, **exc.body()}
        except Exception as exc:  # no message may end the connection or the server
            return {
                "type": "error",
                "status": 500,
                "error": f"{type(exc).__name__}: {exc}",
                "field": None,
            }

    return Guard(app, token, max_body, max_upload)


async def _receive(websocket: WebSocket) -> str | None:
    """The next text message (None for a binary one); WebSocketDisconnect at the end."""
    message = await websocket.receive()
    if message["type"] == "websocket.disconnect":
        raise WebSocketDisconnect(message.get("code", 1000))
    return message.get("text")


def _fill_params(params: dict[str, Any]) -> dict[str, Any]:
    """Check client fill parameters against the fill stage's own (FillParams); a path
    parameter is refused, the server names the files."""
    from stages.fill import FillParams

    for name in params:
        if name in FILL_PATH_PARAMS:
            raise RequestError(
                422,
                f"params.{name}: a path parameter cannot be sent; give faces as a list",
                f"params.{name}",
            )
    try:
        checked = FillParams(**params, faces=Path("faces.txt"))
    except ValidationError as exc:
        err = validation_error(exc, drop=())
        err.field = f"params.{err.field}" if err.field else "params"
        err.message = f"params.{err.message}" if err.field != "params" else err.message
        raise err from None
    return checked.model_dump(mode="json", include=set(params))


def _brush_params(params: dict[str, Any]) -> dict[str, Any]:
    for name in params:
        if name not in BRUSH_PARAMS:
            raise RequestError(
                422,
                f"params.{name}: not a brush parameter a client may set; "
                f"choose from {', '.join(sorted(BRUSH_PARAMS))}",
                f"params.{name}",
            )
    from stages.make_brush import MakeBrushParams

    try:
        checked = MakeBrushParams(**params)
    except ValidationError as exc:
        err = validation_error(exc, drop=())
        err.field = f"params.{err.field}"
        raise err from None
    return checked.model_dump(mode="json", include=set(params))
