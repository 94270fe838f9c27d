"""The add-on's client of `gloss serve`: standard library only (Blender's Python has no extra
packages), no bpy, so it is tested without Blender too.

    client = Client("http://127.0.0.1:8765", token="")
    sid = client.open_session("fish")        # waits for the session to open
    mesh = client.mesh(sid)                  # {"vertices", "faces", "uv"}: the face indices
    job = client.fill(sid, faces=[...], brush=None)
    state = client.wait(sid, job, on_progress=print)
    png = client.texture(sid)                # bytes of the current albedo PNG
    views = client.views(sid)                # [{"id", "width", "height"}]: images to pick on
    job = client.brush_from_rect(sid, "boxed", views[0]["id"], [60, 50, 130, 120])
"""

from __future__ import annotations

import json
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Callable
from typing import Any

RUNNING = ("queued", "running")


class ServerError(RuntimeError):
    """An error reply of the server (its message and the field it names), or no reply."""

    def __init__(self, message: str, status: int | None = None, field: str | None = None):
        super().__init__(message)
        self.status, self.field = status, field


class Client:
    """HTTP calls to one `gloss serve` (`url` like http://127.0.0.1:8765; `token` the one it
    printed at start when it binds to a non-loopback address, else empty)."""

    def __init__(self, url: str, token: str = "", timeout: float = 30.0):
        parsed = urllib.parse.urlparse(url.strip())
        if parsed.scheme not in ("http", "https") or not parsed.netloc:
            raise ServerError(f"server address {url!r} is not an http:// URL: give e.g. "
                              "http://127.0.0.1:8765 (what gloss serve prints)")
        self.url = f"{parsed.scheme}://{parsed.netloc}"
        self.token = token.strip()
        self.timeout = timeout

    # --- plumbing --------------------------------------------------------------------------
    def request(self, method: str, path: str, body: Any = None,
                content_type: str = "application/json") -> bytes:
        """The reply's bytes; ServerError with the server's own message on an error reply.
        `body`: JSON-ready, or bytes sent as they are with `content_type`."""
        data = body if isinstance(body, bytes) else None if body is None else json.dumps(
            body).encode()
        headers = {"Accept": "application/json"}
        if data is not None:
            headers["Content-Type"] = content_type
        if self.token:
            headers["Authorization"] = f"Bearer {self.token}"
        req = urllib.request.Request(self.url + path, data=data, method=method, headers=headers)
        try:
            with urllib.request.urlopen(req, timeout=self.timeout) as reply:
                return reply.read()
        except urllib.error.HTTPError as exc:
            try:
                detail = json.loads(exc.read() or b"{}")
            except ValueError:
                detail = {}
            raise ServerError(detail.get("error") or f"HTTP {exc.code} from {path}", exc.code,
                              detail.get("field")) from None
        except (urllib.error.URLError, OSError) as exc:
            reason = getattr(exc, "reason", exc)
            raise ServerError(f"no reply from {self.url} ({reason}): is `gloss serve` running "
                              "there?") from None

    def json(self, method: str, path: str, body: Any = None) -> Any:
        return json.loads(self.request(method, path, body))

    # --- the API ---------------------------------------------------------------------------
    def meshes(self) -> list[str]:
        return list(self.json("GET", "/api/meshes")["meshes"])

    def sessions(self) -> list[dict]:
        return list(self.json("GET", "/api/sessions")["sessions"])

    def upload(self, name: str, data: bytes) -> dict:
        """Send a mesh file (`name` like object.obj); the server checks it. Returns {"upload":
        digest, "mesh": its mesh id, "faces", ...}."""
        path = f"/api/uploads?name={urllib.parse.quote(name)}"
        return json.loads(self.request("POST", path, data, "application/octet-stream"))

    def open_session(self, mesh: str | None = None,
                     on_progress: Callable[[dict], None] | None = None, timeout: float = 3600.0,
                     upload: str | None = None) -> str:
        """A new session of the DAG's `mesh`, or of an `upload` (its digest), once its mesh,
        model and brush are ready (made or restored); returns its id."""
        body = {"upload": upload} if upload else {"mesh": mesh}
        reply = self.json("POST", "/api/sessions", body)
        sid = reply["session"]["id"]
        self.wait(sid, reply["job"], on_progress, timeout)
        return sid

    def state(self, sid: str) -> dict:
        return self.json("GET", f"/api/sessions/{_quote(sid)}")["session"]

    def mesh(self, sid: str) -> dict:
        """The working mesh the face indices refer to: vertices (V, 3), faces (F, 3), uv (V, 2)
        as lists."""
        return self.json("GET", f"/api/sessions/{_quote(sid)}/mesh.json")

    def texture(self, sid: str) -> bytes | None:
        """The current albedo as PNG bytes, or None before the first fill."""
        try:
            return self.request("GET", f"/api/sessions/{_quote(sid)}/texture.png")
        except ServerError as exc:
            if exc.status == 404:
                return None
            raise

    def fill(self, sid: str, faces: list[int], brush: str | None = None,
             params: dict | None = None) -> str:
        """Queue a fill of `faces` (with a session brush, or the DAG's); returns the job id."""
        body = {"faces": [int(f) for f in faces], "params": params or {}}
        if brush:
            body["brush"] = brush
        return self.json("POST", f"/api/sessions/{_quote(sid)}/fill", body)["job"]

    def brush(self, sid: str, name: str, faces: list[int], view: str | None = None,
              source: str = "view") -> str:
        """Queue a brush `name` sampled from `faces` as a view sees them (the DAG's brush view
        when `view` is None) or, with source "texture", in the session's current texture;
        returns the job id."""
        body: dict[str, Any] = {"name": name, "faces": [int(f) for f in faces], "source": source}
        if view and source == "view":
            body["view"] = view
        return self.json("POST", f"/api/sessions/{_quote(sid)}/brush", body)["job"]

    def views(self, sid: str) -> list[dict]:
        """The views a brush from a view may read, [{"id", "width", "height"}] (the size of
        their images); ServerError (409) saying what the DAG lacks when it has none."""
        return list(self.json("GET", f"/api/sessions/{_quote(sid)}/views")["views"])

    def view_image(self, sid: str, view: str) -> bytes:
        """A view's de-lit image as PNG bytes (16-bit sRGB): what a brush from it samples."""
        return self.request("GET", f"/api/sessions/{_quote(sid)}/views/{_quote(view)}/image.png")

    def brush_from_rect(self, sid: str, name: str, view: str, rect: list[float]) -> str:
        """Queue a brush `name` from the faces the camera of `view` sees inside `rect` (x0, y0,
        x1, y1) in pixels of its image (x right, y down from the top-left corner); returns the
        job id."""
        body = {"name": name, "view": view, "rect": [float(v) for v in rect]}
        return self.json("POST", f"/api/sessions/{_quote(sid)}/brush", body)["job"]

    def step(self, sid: str, kind: str) -> str:
        """Queue "undo" or "redo"; returns the job id."""
        if kind not in ("undo", "redo"):
            raise ValueError(f"kind must be 'undo' or 'redo', got {kind!r}")
        return self.json("POST", f"/api/sessions/{_quote(sid)}/{kind}")["job"]

    def cancel(self, sid: str, job: str | None = None) -> None:
        self.json("POST", f"/api/sessions/{_quote(sid)}/cancel", {"job": job} if job else {})

    def job(self, sid: str, job: str) -> dict:
        """A job's state ("queued", "running", "done", "failed", "cancelled"), its last
        progress ({"desc", "done", "total", "left"}) and, when done, its result."""
        return self.json("GET", f"/api/sessions/{_quote(sid)}/jobs/{_quote(job)}")

    def wait(self, sid: str, job: str, on_progress: Callable[[dict], None] | None = None,
             timeout: float = 3600.0, poll: float = 0.25) -> dict:
        """Poll a job until it ends; returns its final state; ServerError if it failed, was
        cancelled or ran past `timeout` seconds."""
        end = time.monotonic() + timeout
        while True:
            state = self.job(sid, job)
            if on_progress is not None:
                on_progress(state)
            if state["state"] not in RUNNING:
                break
            if time.monotonic() > end:
                raise ServerError(f"job {job} still {state['state']} after {timeout:.0f} s")
            time.sleep(poll)
        if state["state"] != "done":
            raise ServerError(f"{state['kind']} {state['state']}: "
                              f"{state.get('error') or 'no reason given'}")
        return state


def progress_text(state: dict) -> str:
    """One line for a job state: "fill running: completion batches 3/8 (12 s left)"."""
    line = f"{state.get('kind', 'job')} {state.get('state', '?')}"
    progress = state.get("progress") or {}
    if progress.get("total"):
        line += f": {progress.get('desc') or 'steps'} {progress.get('done', 0)}/{progress['total']}"
        if progress.get("left") is not None:
            line += f" ({float(progress['left']):.0f} s left)"
    return line


def _quote(part: str) -> str:
    return urllib.parse.quote(str(part), safe="")
