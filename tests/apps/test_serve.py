"""`gloss serve`: sessions over a tiny DAG (the `gloss fill` test's), through FastAPI's TestClient
and through the real server (uvicorn in a subprocess) for the token.

The fills are real runs of the fill stage with a tiny random model: what is checked is where
the texture changes, not what it looks like."""

from __future__ import annotations

import io
import json
import time
from pathlib import Path

import numpy as np
import pytest

fastapi = pytest.importorskip("fastapi", reason="the serve extra is not installed")

from fastapi.testclient import TestClient  # noqa: E402
from starlette.websockets import WebSocketDisconnect  # noqa: E402

from stages.apps.brush import load_brush  # noqa: E402
from stages.apps.coverage import texel_map  # noqa: E402
from stages.apps.fill import selection_from_faces  # noqa: E402
from stages.apps.serve import create_app, three_folder  # noqa: E402
from stages.geometry.raycast import RayCaster, render_gbuffer  # noqa: E402
from stages.io.mesh_artifact import load_prepared  # noqa: E402
from tests.apps.scenes import one_view, true_texture  # noqa: E402
from tests.apps.serving import DAG, FACES_A, FACES_B, FAST, FISH_DAG, gloss_serve, wait_job  # noqa: E402
from tests.apps.upstream import VIEW  # noqa: E402

JSON = {"content-type": "application/json"}


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    """(folder with dag.yaml, store path), and a slot table of its own (the runs do not wait for
    other gloss processes of the machine)."""
    folder = tmp_path_factory.mktemp("serve")
    (folder / "dag.yaml").write_text(DAG)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("GLOSS_SLOT_DIR", str(folder / "slots"))
        yield folder, folder / "store"


def _client(app):
    return TestClient(app, base_url="http://127.0.0.1:8765")


def _ws(client, url, **headers):
    """A WebSocket session (the TestClient's own Host header for it is 'testserver')."""
    return client.websocket_connect(url, headers={"Host": "127.0.0.1:8765", **headers})


def _wait(client, sid, job, timeout=120.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        state = client.get(f"/api/sessions/{sid}/jobs/{job}").json()
        if state["state"] not in ("queued", "running"):
            return state
        time.sleep(0.1)
    raise AssertionError(f"job {job} still running after {timeout} s")


def _texture(client, sid) -> bytes:
    reply = client.get(f"/api/sessions/{sid}/texture.png")
    assert reply.status_code == 200, reply.text
    return reply.content


def _pixels(png: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)))


def _events_until(ws, done_job, kinds=("done", "failed", "cancelled")):
    events = []
    while True:
        event = ws.receive_json()
        events.append(event)
        if event.get("job") == done_job and event["type"] in kinds:
            return events


def _prepared_mesh(app, sid):
    manager = app.app.state.manager
    record = manager.get(sid).base_outputs["prepare_mesh"]["mesh"]
    return load_prepared(manager.store.output_path(record)).mesh


@pytest.fixture(scope="module")
def session(served):
    """A session of the ball with a brush from a region of the view and one fill (faces A) with
    it: (sid, texture after A, the region's faces, the app, its client)."""
    folder, store = served
    app = create_app(store, folder / "dag.yaml")
    with _client(app) as client:
        reply = client.post("/api/sessions", json={"mesh": "ball"})
        assert reply.status_code == 201, reply.text
        sid = reply.json()["session"]["id"]
        assert _wait(client, sid, reply.json()["job"])["state"] == "done"
        mesh = _prepared_mesh(app, sid)
        weights = one_view(mesh, RayCaster(mesh), true_texture(48)).face_weights
        region = [int(f) for f in np.argsort(weights)[::-1][:40]]
        brush = client.post(f"/api/sessions/{sid}/brush", json={"name": "region", "faces": region})
        assert brush.status_code == 202, brush.text
        fill = client.post(
            f"/api/sessions/{sid}/fill", json={"faces": FACES_A, "brush": "region", "params": FAST}
        )
        assert fill.status_code == 202, fill.text
        for reply in (brush, fill):
            job = _wait(client, sid, reply.json()["job"])
            assert job["state"] == "done", job
        yield sid, _texture(client, sid), region, app, client  # the app stays up, its worker warm


def test_a_brush_from_a_region_of_a_view_is_used_by_a_fill(session):
    sid, _, region, app, client = session
    state = client.get(f"/api/sessions/{sid}").json()["session"]
    assert state["brushes"] == ["region"] and state["history"][0]["brush"] == "region"
    session = app.app.state.manager.get(sid)
    brush = load_brush(
        app.app.state.manager.store.output_path(session.brushes["region"].outputs["brush"])
    )
    assert brush.source == "view" and brush.info["faces"] == len(region)
    reply = client.post(f"/api/sessions/{sid}/fill", json={"faces": [0], "brush": "nope"})
    job = _wait(client, sid, reply.json()["job"])
    assert job["state"] == "failed" and "no brush 'nope'" in job["error"]


def test_a_brush_from_a_region_of_the_current_texture_samples_that_texture(session):
    sid, after_a, _, app, client = session
    reply = client.post(f"/api/sessions/{sid}/brush",
                        json={"name": "filled", "faces": FACES_A, "source": "texture"})
    assert reply.status_code == 202, reply.text
    assert _wait(client, sid, reply.json()["job"])["state"] == "done"
    manager = app.app.state.manager
    step = manager.get(sid).brushes["filled"]
    brush = load_brush(manager.store.output_path(step.outputs["brush"]))
    assert brush.source == "mesh" and 0 < brush.info["faces"] <= len(FACES_A)
    # it sampled the texture after fill A, copied into the session folder byte for byte
    copied = Path(step.params["texture"])
    assert copied.is_relative_to(manager.root / sid)
    assert (copied / "albedo.png").read_bytes() == after_a
    assert client.get(f"/api/sessions/{sid}").json()["session"]["brushes"] == ["filled", "region"]
    refused = client.post(f"/api/sessions/{sid}/brush", json={
        "name": "x", "faces": FACES_A, "source": "texture", "view": "view-0000"})
    assert refused.status_code == 422 and "reads no view" in refused.json()["error"]


def _face_ids(app, sid):
    """(192, 192) int: the face the test view's camera (tests/apps/upstream.py's, 192 px) sees
    at each pixel of its image, -1 for background, from the geometry buffer of the view."""
    from stages.geometry.sampling import sample_global_cameras

    mesh = _prepared_mesh(app, sid)
    camera = sample_global_cameras(1, np.random.default_rng(0), resolution=192)[0]
    return render_gbuffer(mesh, camera, RayCaster(mesh)).face_id


def _faces_seen(app, sid, region):
    """The faces the test view sees at the pixels image[y0:y1, x0:x1] of a whole-pixel
    rectangle, or at those of a (192, 192) bool mask."""
    ids = _face_ids(app, sid)
    if not isinstance(region, np.ndarray):
        x0, y0, x1, y1 = (int(v) for v in region)
        region = np.s_[y0:y1, x0:x1]
    seen = np.unique(ids[region])
    return seen[seen >= 0]


def _diamond(cx, cy, r, n):
    """n points (x, y) around the outline |x - cx| + |y - cy| = r, and the (192, 192) mask of
    the pixel centres inside it."""
    t = np.linspace(0.0, 4.0, n, endpoint=False)
    side, f = np.floor(t).astype(int), (t - np.floor(t))[:, None]
    corners = np.array([(cx, cy - r), (cx + r, cy), (cx, cy + r), (cx - r, cy)])
    points = corners[side] + f * (corners[(side + 1) % 4] - corners[side])
    rows, cols = np.mgrid[0:192, 0:192] + 0.5
    return points.tolist(), np.abs(cols - cx) + np.abs(rows - cy) < r


def test_a_brush_from_a_rectangle_on_a_view_image_has_the_faces_it_sees(session):
    sid, _, _, app, client = session
    assert client.get(f"/api/sessions/{sid}/views").json() == {
        "views": [{"id": VIEW, "width": 192, "height": 192}]}
    image = client.get(f"/api/sessions/{sid}/views/{VIEW}/image.png")
    assert image.status_code == 200 and image.headers["content-type"] == "image/png"
    assert _pixels(image.content).shape == (192, 192, 3)
    rect = [60, 50, 130, 120]
    reply = client.post(f"/api/sessions/{sid}/brush",
                        json={"name": "boxed", "view": VIEW, "rect": rect})
    assert reply.status_code == 202, reply.text
    job = _wait(client, sid, reply.json()["job"])
    assert job["state"] == "done" and job["result"]["brush"] == "boxed", job
    manager = app.app.state.manager
    step = manager.get(sid).brushes["boxed"]
    faces = np.loadtxt(step.params["faces"], dtype=np.int64, ndmin=1)
    expected = _faces_seen(app, sid, rect)
    assert len(expected) > 20 and np.array_equal(faces, expected)
    assert step.params["source"] == "view" and step.params["view"] == VIEW
    brush = load_brush(manager.store.output_path(step.outputs["brush"]))
    assert brush.source == "view" and brush.info["faces"] == len(expected)
    assert "boxed" in client.get(f"/api/sessions/{sid}").json()["session"]["brushes"]


def test_a_brush_from_a_lasso_on_a_view_image_has_the_faces_it_sees(session):
    """A lasso (a diamond of 4096 points, the most a lasso may have) gives the faces the view
    sees inside it, not those of its bounding box; one that crosses itself (a bow tie) is taken
    too; one point more is refused naming the field."""
    sid, _, _, app, client = session
    lasso, inside = _diamond(95.3, 85.2, 36.1, 4096)  # no pixel centre on its edges
    refused = client.post(f"/api/sessions/{sid}/brush",
                          json={"name": "long", "view": VIEW, "lasso": lasso + lasso[:1]})
    assert refused.status_code == 422 and refused.json()["field"] == "lasso", refused.text
    assert "at most 4096 items" in refused.json()["error"]
    reply = client.post(f"/api/sessions/{sid}/brush",
                        json={"name": "lassoed", "view": VIEW, "lasso": lasso})
    assert reply.status_code == 202, reply.text
    job = _wait(client, sid, reply.json()["job"])
    assert job["state"] == "done" and job["result"]["brush"] == "lassoed", job
    step = app.app.state.manager.get(sid).brushes["lassoed"]
    faces = np.loadtxt(step.params["faces"], dtype=np.int64, ndmin=1)
    expected = _faces_seen(app, sid, inside)
    assert len(expected) > 20 and np.array_equal(faces, expected)
    box = _faces_seen(app, sid, [59, 49, 132, 122])  # the diamond's bounding box
    assert len(set(box) - set(faces)) > 10
    bow = [[60, 50], [130, 120], [130, 50], [60, 120]]
    reply = client.post(f"/api/sessions/{sid}/brush",
                        json={"name": "bow", "view": VIEW, "lasso": bow})
    assert reply.status_code == 202, reply.text
    assert _wait(client, sid, reply.json()["job"])["state"] == "done"


def test_fill_changes_the_selection_only_and_undo_restores_it(session):
    sid, after_a, _, app, client = session
    with (
        _ws(client, f"/api/sessions/{sid}/events") as ws,
        _ws(client, f"/api/sessions/{sid}/events") as watcher,
    ):
        assert ws.receive_json()["type"] == "state" and watcher.receive_json()["type"] == "state"
        # fill B and an undo, sent at once: the undo waits for the fill
        ws.send_text(json.dumps({"type": "fill", "faces": FACES_B, "params": FAST}))
        fill = ws.receive_json()
        assert fill["type"] == "accepted", fill
        ws.send_text(json.dumps({"type": "undo"}))
        events = _events_until(ws, fill["job"])
        undo = next(e for e in events if e["type"] == "accepted")
        kinds = [(e["type"], e.get("job")) for e in events]
        assert ("running", fill["job"]) in kinds and ("progress", fill["job"]) in kinds
        assert ("running", undo["job"]) not in kinds  # queued behind the fill
        seen = _events_until(watcher, fill["job"])  # a second client sees the same events
        assert next(e for e in seen if e.get("type") == "done")["job"] == fill["job"]
        assert _wait(client, sid, undo["job"])["state"] == "done"
        # undo restores the texture after A byte for byte; redo gives B back
        assert _texture(client, sid) == after_a
        redo = client.post(f"/api/sessions/{sid}/redo").json()["job"]
        assert _wait(client, sid, redo)["state"] == "done"
        after_b = _texture(client, sid)

        # B changed texels of its own faces and nothing else
        a, b = _pixels(after_a), _pixels(after_b)
        mesh = _prepared_mesh(app, sid)
        selection = selection_from_faces(texel_map(mesh, a.shape[0]), np.array(FACES_B))
        changed = np.any(a != b, axis=-1)
        assert changed.any() and changed[selection].mean() > 0.5
        assert not changed[~selection].any(), f"{changed[~selection].sum()} texels outside"
        state = client.get(f"/api/sessions/{sid}").json()["session"]
        assert state["cursor"] == 2 and state["steps"] == 2 and state["can_undo"]


def test_a_restarted_server_keeps_the_history(served, session):
    folder, store = served
    sid, *_ = session
    with _client(create_app(store, folder / "dag.yaml")) as client:
        before = client.get(f"/api/sessions/{sid}").json()["session"]
        texture = _texture(client, sid)
    with _client(create_app(store, folder / "dag.yaml")) as client:  # a new server
        listed = {s["id"]: s for s in client.get("/api/sessions").json()["sessions"]}
        assert listed[sid] == before and _texture(client, sid) == texture
        pins = json.loads((store / "pins.json").read_text())
        assert all(step["key"] in pins for step in before["history"])
        if before["cursor"]:
            job = client.post(f"/api/sessions/{sid}/undo").json()["job"]
            assert _wait(client, sid, job)["state"] == "done"
            assert client.get(f"/api/sessions/{sid}").json()["session"]["cursor"] == (
                before["cursor"] - 1
            )
            job = client.post(f"/api/sessions/{sid}/redo").json()["job"]
            assert _wait(client, sid, job)["state"] == "done"
            assert _texture(client, sid) == texture


def test_export_gives_glb_and_usdz_downloads(session):
    sid, _, _, _, client = session
    reply = client.post(f"/api/sessions/{sid}/export", json={"formats": ["glb", "usdz"]})
    assert reply.status_code == 202, reply.text
    job = _wait(client, sid, reply.json()["job"])
    assert job["state"] == "done", job
    export = job["result"]["export"]
    assert job["result"]["files"] == ["ball.glb", "ball.usdz"]
    glb = client.get(f"/api/sessions/{sid}/exports/{export}/ball.glb")
    assert glb.status_code == 200 and glb.content[:4] == b"glTF"
    usdz = client.get(f"/api/sessions/{sid}/exports/{export}/ball.usdz")
    assert usdz.status_code == 200 and usdz.content[:2] == b"PK"  # a zip archive
    for name in ("..%2Fsession.json", "..", ".glb", "export.json", "ball.glb%00"):
        reply = client.get(f"/api/sessions/{sid}/exports/{export}/{name}")
        assert reply.status_code == 404, (name, reply.text)
        assert reply.json()["error"], name


def test_a_cancelled_fill_leaves_the_history_and_the_next_job_runs(served, session):
    _, store = served
    sid, _, _, _, client = session
    with _ws(client, f"/api/sessions/{sid}/events") as ws:
        before = ws.receive_json()["session"]
        ws.send_text(json.dumps({"type": "fill", "faces": [700, 701], "params": FAST}))
        job = ws.receive_json()["job"]
        while (event := ws.receive_json())["type"] != "runs":  # the run is keyed and starts
            assert event["type"] in ("queued", "running"), event
        (key,) = event["runs"].values()
        ws.send_text(json.dumps({"type": "undo"}))  # queued behind the fill
        while (event := ws.receive_json())["type"] != "accepted":
            pass
        undo = event["job"]
        ws.send_text(json.dumps({"type": "cancel"}))  # the running job and the queued one
        events = _events_until(ws, undo)
        cancelled = {e["job"] for e in events if e["type"] == "cancelled"}
        assert cancelled == {job, undo}, events
        after = client.get(f"/api/sessions/{sid}").json()["session"]
        assert after["history"] == before["history"] and after["cursor"] == before["cursor"]
        assert not (store / "runs" / key[:2] / f"{key}.json").exists()  # nothing published
        assert client.get("/api/health").json() == {"ok": True}
    # the cancel killed the session's worker process; the next job starts a fresh one
    job = client.post(f"/api/sessions/{sid}/export", json={"formats": ["glb"]}).json()["job"]
    assert _wait(client, sid, job)["state"] == "done"


def test_malformed_and_hostile_requests_get_a_clear_4xx(served, session):
    folder, store = served
    sid, *_ = session
    app = create_app(store, folder / "dag.yaml", max_body=4096)
    bad = [
        ("post", "/api/sessions", {"content": b"{not json", "headers": JSON}, 400, None),
        ("post", "/api/sessions", {"content": b"mesh=ball"}, 400, None),
        ("post", "/api/sessions", {"json": [1, 2]}, 422, None),
        ("post", "/api/sessions", {"json": {"mesh": 3}}, 422, "mesh"),
        ("post", "/api/sessions", {"json": {"mesh": "nope"}}, 404, "mesh"),
        ("post", "/api/sessions", {"json": {"mesh": "ball", "x": 1}}, 422, "x"),
        ("post", f"/api/sessions/{sid}/fill", {"json": {"faces": "all"}}, 422, "faces"),
        ("post", f"/api/sessions/{sid}/fill", {"json": {"faces": [1, -2]}}, 422, "faces.1"),
        ("post", f"/api/sessions/{sid}/fill", {"json": {"faces": []}}, 422, "faces"),
        ("post", f"/api/sessions/{sid}/fill", {"json": {"faces": [0, 99999]}}, 422, "faces.1"),
        (
            "post",
            f"/api/sessions/{sid}/fill",
            {"json": {"faces": [0], "params": {"blend_margin": -1}}},
            422,
            "params.blend_margin",
        ),
        (
            "post",
            f"/api/sessions/{sid}/fill",
            {"json": {"faces": [0], "params": {"uv_mask": "/etc/passwd"}}},
            422,
            "params.uv_mask",
        ),
        (
            "post",
            f"/api/sessions/{sid}/fill",
            {"json": {"faces": [0], "params": {"nope": 1}}},
            422,
            "params.nope",
        ),
        (
            "post",
            f"/api/sessions/{sid}/fill",
            {"json": {"faces": [0], "brush": "../x"}},
            422,
            "brush",
        ),
        ("post", f"/api/sessions/{sid}/fill", {"json": {"faces": list(range(5000))}}, 413, None),
        (  # a chunked body with no length
            "post",
            f"/api/sessions/{sid}/fill",
            {"content": iter([b'{"faces": [' + b"1, " * 3000 + b"1]}"]), "headers": JSON},
            413,
            None,
        ),
        (
            "post",
            "/api/sessions/0123456789abcdef0123456789abcdef/fill",
            {"json": {"faces": [0]}},
            404,
            "session",
        ),
        ("get", "/api/sessions/..%2F..%2Fpins.json", {}, 404, None),
        ("get", "/api/sessions/..", {}, 404, None),
        ("get", "/api/sessions/%2e%2e", {}, 404, "session"),
        ("get", "/api/sessions/" + "a" * 5000, {}, 404, "session"),
        ("get", f"/api/sessions/{sid}/exports/99/ball.glb", {}, 404, "index"),
        ("get", f"/api/sessions/{sid}/exports/x/ball.glb", {}, 422, "index"),
        ("post", f"/api/sessions/{sid}/export", {"json": {"formats": ["exe"]}}, 422, "formats.0"),
        ("post", f"/api/sessions/{sid}/cancel", {"json": {"job": 5}}, 422, "job"),
        ("delete", "/api/sessions/0123456789abcdef0123456789abcdef", {}, 404, "session"),
        *(
            ("post", f"/api/sessions/{sid}/brush", {"json": {"name": "r", **body}}, status, field)
            for body, status, field in [
                ({"view": VIEW, "rect": [0, 0, 10]}, 422, "rect"),
                ({"view": VIEW, "rect": ["a", 0, 10, 10]}, 422, "rect.0"),
                ({"view": VIEW, "rect": [0, 0, 500, 10]}, 422, "rect"),  # off the image
                ({"view": VIEW, "rect": [50, 50, 10, 10]}, 422, "rect"),  # x1 < x0
                ({"view": VIEW, "rect": [10.1, 10.1, 10.4, 10.4]}, 422, "rect"),  # no pixel
                ({"view": VIEW, "rect": [0, 0, 5, 5]}, 422, "rect"),  # background only
                ({"rect": [60, 50, 130, 120]}, 422, "view"),
                ({"view": "view-9999", "rect": [60, 50, 130, 120]}, 422, "view"),
                ({"view": "../x", "rect": [60, 50, 130, 120]}, 422, "view"),
                ({"view": VIEW, "rect": [60, 50, 130, 120], "faces": [1]}, 422, "rect"),
                ({"view": VIEW}, 422, "faces"),
                ({"rect": [60, 50, 130, 120], "source": "texture"}, 422, "rect"),
                ({"view": VIEW, "lasso": [[60, 50], [130, 120]]}, 422, "lasso"),  # 2 points
                ({"view": VIEW, "lasso": []}, 422, "lasso"),
                ({"view": VIEW, "lasso": [[60, 50], [130], [60, 120]]}, 422, "lasso.1"),
                ({"view": VIEW, "lasso": [[60, 50], [130, 9, 1], [60, 120]]}, 422, "lasso.1"),
                ({"view": VIEW, "lasso": [[60, 50], ["a", 9], [60, 120]]}, 422, "lasso.1.0"),
                ({"view": VIEW, "lasso": "60,50 130,120 60,120"}, 422, "lasso"),
                ({"view": VIEW, "lasso": [[60, 50], [300, 120], [60, 120]]}, 422, "lasso"),
                ({"view": VIEW, "lasso": [[60, 50], [-1, 120], [60, 120]]}, 422, "lasso"),
                ({"view": VIEW, "lasso": [[60, 50], [90, 80], [120, 110]]}, 422, "lasso"),
                ({"view": VIEW, "lasso": [[0, 0], [5, 0], [0, 5]]}, 422, "lasso"),  # background
                ({"lasso": [[60, 50], [130, 120], [60, 120]]}, 422, "view"),
                ({"view": "view-9999", "lasso": [[60, 50], [130, 120], [60, 120]]}, 422, "view"),
                ({"view": VIEW, "lasso": [[60, 50], [130, 120], [60, 120]],
                  "rect": [60, 50, 130, 120]}, 422, "lasso"),
                ({"view": VIEW, "lasso": [[60, 50], [130, 120], [60, 120]], "faces": [1]}, 422,
                 "lasso"),
                ({"lasso": [[60, 50], [130, 120], [60, 120]], "source": "texture"}, 422,
                 "lasso"),
            ]
        ),
        *(  # NaN and Infinity, which Python's JSON reader takes
            ("post", f"/api/sessions/{sid}/brush", {"content": '{"name": "r", "view": "'
             f'{VIEW}", "lasso": [[60, 50], {point}, [60, 120]]}}', "headers": JSON}, 422, field)
            for point, field in [("[NaN, 9]", "lasso.1.0"), ("[130, Infinity]", "lasso.1.1"),
                                 ("[130, -Infinity]", "lasso.1.1")]
        ),
        ("get", f"/api/sessions/{sid}/views/view-9999/image.png", {}, 404, "view"),
        ("get", f"/api/sessions/{sid}/views/..%2F..%2Fpins.json/image.png", {}, 404, None),
        ("get", f"/api/sessions/{sid}/views/%2e%2e/image.png", {}, 404, "view"),
        ("get", f"/api/sessions/{sid}/jobs/0123456789abcdef", {}, 404, "job"),
    ]
    with _client(app) as client:
        for method, url, kwargs, status, field in bad:
            reply = getattr(client, method)(url, **kwargs)
            assert reply.status_code == status, (url, kwargs, reply.text)
            body = reply.json()
            assert body["error"] and body["field"] == field, (url, body)
        for region, says in [
            ({"rect": [0, 0, 5, 5]}, "sees no face of the mesh"),
            ({"rect": [0, 0, 500, 10]}, "not inside the 192 x 192 image"),
            ({"lasso": [[0, 0], [5, 0], [0, 5]]}, "sees no face of the mesh"),
            ({"lasso": [[60, 50], [300, 120], [60, 120]]},
             "point 1 (300, 120) of the outline is not inside the 192 x 192 image"),
            ({"lasso": [[60, 50], [90, 80], [120, 110]]}, "holds no pixel centre"),
            ({"lasso": [[60, 50], [130, 120]]}, "at least 3 items"),
            ({"lasso": [[60, 50], [130, 120], [60, 120]], "rect": [60, 50, 130, 120]},
             "not rect and lasso"),
        ]:
            reply = client.post(f"/api/sessions/{sid}/brush",
                                json={"name": "r", "view": VIEW, **region})
            assert says in reply.json()["error"], reply.json()
        nan = json.dumps({"name": "r", "view": VIEW, "lasso": [[60, 50], [float("nan"), 9],
                                                               [60, 120]]})  # NaN, unquoted
        reply = client.post(f"/api/sessions/{sid}/brush", content=nan, headers=JSON)
        assert "finite number" in reply.json()["error"], reply.json()
        with _ws(client, "/api/sessions/0123456789abcdef0123456789abcdef/events") as ws:
            reply = ws.receive_json()
            assert reply["type"] == "error" and reply["field"] == "session", reply
            with pytest.raises(WebSocketDisconnect):
                ws.receive_json()
        with _ws(client, f"/api/sessions/{sid}/events") as ws:
            assert ws.receive_json()["type"] == "state"
            for text, field in [
                ("{oops", None),
                ("[1, 2]", None),
                (json.dumps({"type": "explode"}), None),
                (json.dumps({"type": "fill"}), "fill.faces"),
                (json.dumps({"type": "fill", "faces": ["a"]}), "fill.faces.0"),
                (json.dumps({"type": "cancel", "job": "../../x"}), "cancel.job"),
                (json.dumps({"type": "brush", "name": "r", "view": VIEW, "rect": [0, 0, 5, 5]}),
                 "rect"),
                (json.dumps({"type": "brush", "name": "r", "rect": [1, 2, 3]}), "brush.rect"),
                (json.dumps({"type": "brush", "name": "r", "view": VIEW,
                             "lasso": [[0, 0], [5, 0], [0, 5]]}), "lasso"),
                (json.dumps({"type": "brush", "name": "r", "lasso": [[1, 2]]}), "brush.lasso"),
                ("x" * 5000, None),
            ]:
                ws.send_text(text)
                reply = ws.receive_json()
                assert reply["type"] == "error" and reply["error"], (text, reply)
                assert reply["field"] == field, (text, reply)
            ws.send_bytes(b"\x00\xff")
            assert ws.receive_json()["error"].startswith("send messages as JSON text")
            ws.send_text(json.dumps({"type": "ping"}))
            assert ws.receive_json() == {"type": "pong"}
        assert client.get("/api/health").json() == {"ok": True}
        # random bodies (seeded) to every operation of an unknown session: all refused, no 5xx
        rng = np.random.default_rng(0)
        nobody = "f" * 32
        for _ in range(60):
            body = _random_json(rng, depth=3)
            for url in ("/api/sessions", *(f"/api/sessions/{nobody}/{op}" for op in OPS)):
                if url == "/api/sessions" and isinstance(body, dict) and body.get("mesh"):
                    continue
                reply = client.post(url, content=json.dumps(body), headers=JSON)
                assert 400 <= reply.status_code < 500, (url, body, reply.text)
            raw = bytes(rng.integers(0, 256, int(rng.integers(1, 64)), dtype=np.uint8))
            reply = client.post(f"/api/sessions/{nobody}/fill", content=raw, headers=JSON)
            assert 400 <= reply.status_code < 500, (raw, reply.text)
        # no DNS rebinding, no other web page driving the server
        assert client.get("/api/health", headers={"Host": "evil.example"}).status_code == 403
        evil = {"Origin": "http://evil.example"}
        assert client.post(f"/api/sessions/{sid}/undo", headers=evil).status_code == 403
        url = f"/api/sessions/{sid}/events"
        with pytest.raises(WebSocketDisconnect), _ws(client, url, Origin=evil["Origin"]):
            pass
        same = {"Origin": "http://127.0.0.1:8765"}
        assert client.get("/api/health", headers=same).json() == {"ok": True}
    with _client(create_app(store, folder / "dag.yaml", token="s3cret")) as client:
        assert client.get("/api/health").status_code == 401
        assert (
            client.get("/api/health", headers={"Authorization": "Bearer wrong"}).status_code == 401
        )
        assert client.get("/api/health", headers={"Authorization": "Bearer s3cret"}).json() == {
            "ok": True
        }


OPS = ("fill", "brush", "export", "undo", "redo", "cancel")
KEYS = ("faces", "type", "params", "brush", "mesh", "job", "formats", "name", "view", "rect",
        "lasso", "x")


def _random_json(rng, depth):
    """A random JSON value: numbers, strings, lists and objects with the requests' keys."""
    kind = int(rng.integers(0, 6 if depth else 4))
    if kind == 0:
        return int(rng.integers(-(2**40), 2**40))
    if kind == 1:
        return ["", "ball", "../../etc/passwd", "\u0000", "x" * 300, "fill"][int(rng.integers(6))]
    if kind == 2:
        return [None, True, 1.5e308, -0.0][int(rng.integers(4))]
    if kind == 3:
        return []
    if kind == 4:
        return [_random_json(rng, depth - 1) for _ in range(int(rng.integers(1, 4)))]
    return {str(rng.choice(KEYS)): _random_json(rng, depth - 1) for _ in range(rng.integers(1, 4))}


def test_gloss_serve_off_loopback_prints_a_token_and_needs_it(served):
    import httpx

    folder, store = served
    with gloss_serve(folder, store, host="0.0.0.0") as (base, lines):
        end = time.monotonic() + 10
        while len(lines) < 3 and time.monotonic() < end:
            time.sleep(0.05)
        assert "not a loopback address" in lines[0], lines
        token = lines[1].split("Bearer ", 1)[1].strip()
        assert f"#token={token}" in lines[2]  # the page's address carries it
        reply = httpx.get(f"{base}/api/health", timeout=5)
        assert reply.status_code == 401 and reply.json()["field"] == "token"
        ok = httpx.get(f"{base}/api/health", headers={"Authorization": f"Bearer {token}"})
        assert ok.json() == {"ok": True}


def test_the_page_three_js_and_the_working_mesh_are_served(served, session):
    folder, store = served
    sid, *_ = session
    with _client(create_app(store, folder / "dag.yaml")) as client:
        page = client.get("/")
        assert page.status_code == 200 and "/static/app.js" in page.text
        assert "importmap" in page.text and client.get("/static/app.js").status_code == 200
        three = client.get("/static/three/build/three.module.js")
        if three_folder() is None:
            assert three.status_code == 404 and "make setup" in three.json()["error"]
        else:
            assert three.status_code == 200 and "REVISION" in three.text
        assert client.get("/static/three/../../pins.json").status_code == 404
        mesh = client.get(f"/api/sessions/{sid}/mesh.json").json()
        state = client.get(f"/api/sessions/{sid}").json()["session"]
        assert len(mesh["faces"]) == state["faces"] and len(mesh["uv"]) == len(mesh["vertices"])
        alpha = _pixels(client.get(f"/api/sessions/{sid}/alpha.png").content)
        assert alpha.shape == _pixels(_texture(client, sid)).shape[:2] and alpha.max() == 255
    with _client(create_app(store, folder / "dag.yaml", token="s3cret")) as client:
        assert client.get("/").status_code == 200  # the page asks for the token itself
        for url in (f"/api/sessions/{sid}/texture.png",
                    f"/api/sessions/{sid}/views/{VIEW}/image.png"):
            assert client.get(url).status_code == 401
            assert client.get(f"{url}?token=s3cret").status_code == 200


def _chromium():
    """Headless Debian chromium through selenium, drawing WebGL with SwiftShader; skips the test
    when either is missing (`make setup` installs both)."""
    import shutil

    webdriver = pytest.importorskip("selenium.webdriver", reason="selenium is not installed")
    from selenium.webdriver.chrome.service import Service

    driver, browser = shutil.which("chromedriver"), shutil.which("chromium")
    if driver is None or browser is None:
        pytest.skip("Debian chromium and chromium-driver are not installed")
    if three_folder() is None:
        pytest.skip("three.js is not installed (npm)")
    options = webdriver.ChromeOptions()
    options.binary_location = browser
    for arg in (
        "--headless=new",
        "--no-sandbox",
        "--disable-dev-shm-usage",
        "--use-angle=swiftshader",
        "--enable-unsafe-swiftshader",
        "--window-size=900,700",
    ):
        options.add_argument(arg)
    return webdriver.Chrome(service=Service(driver), options=options)


def test_the_page_selects_fills_undoes_and_exports_in_a_browser(served, session):
    import httpx
    from selenium.common.exceptions import TimeoutException
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys
    from selenium.webdriver.support.ui import WebDriverWait

    folder, store = served
    sid, *_ = session
    browser = _chromium()
    try:
        with gloss_serve(folder, store) as (base, printed):
            before = httpx.get(f"{base}/api/sessions/{sid}").json()["session"]
            browser.get(f"{base}/")
            wait = WebDriverWait(browser, 90, poll_frequency=0.2)
            until = wait.until

            def _until(condition):  # on a timeout, say what the page's status shows
                try:
                    return until(condition)
                except TimeoutException:
                    status = browser.find_element(By.ID, "status").text
                    raise AssertionError(
                        f"page status:\n{status}\nserver:\n{''.join(printed)}"
                    ) from None

            wait.until = _until
            wait.until(lambda d: d.find_elements(By.CSS_SELECTOR, f"option[value='{sid}']"))
            browser.find_element(By.CSS_SELECTOR, f"option[value='{sid}']").click()
            loaded = "return document.body.dataset.loaded"
            wait.until(lambda d: d.execute_script(loaded) == sid)  # the mesh and its texture
            browser.execute_script(
                "document.getElementById('radius').value = '0.02';"
                f"document.getElementById('params').value = '{json.dumps(FAST)}';"
            )
            canvas = browser.find_element(By.CSS_SELECTOR, "#view canvas")

            def paint(x, y):  # shift + drag from (x, y) off the canvas centre
                (
                    ActionChains(browser)
                    .key_down(Keys.SHIFT)
                    .move_to_element_with_offset(canvas, x, y)
                    .click_and_hold()
                    .move_by_offset(25, 10)
                    .release()
                    .key_up(Keys.SHIFT)
                    .perform()
                )
                return int(browser.find_element(By.ID, "count").text)

            # a reference brush from faces the view sees (it looks from -x), then a fill with it
            assert paint(-60, 0) > 0, "shift + drag selected no face"
            browser.find_element(By.ID, "refname").clear()
            browser.find_element(By.ID, "refname").send_keys("picked")
            browser.find_element(By.ID, "reference").click()
            wait.until(lambda d: "brush done" in d.find_element(By.ID, "status").text)
            assert browser.find_element(By.ID, "brush").get_attribute("value") == "picked"
            assert browser.find_element(By.ID, "count").text == "0"
            count = paint(0, 0)
            assert count > 0, "shift + drag selected no face"
            browser.find_element(By.ID, "fill").click()
            wait.until(lambda d: "fill done" in d.find_element(By.ID, "status").text)
            filled = httpx.get(f"{base}/api/sessions/{sid}").json()["session"]
            assert filled["cursor"] == before["cursor"] + 1
            assert filled["history"][-1]["faces"] == count
            assert filled["history"][-1]["brush"] == "picked"
            assert "picked" in filled["brushes"]
            assert browser.find_element(By.ID, "count").text == "0"  # the selection clears
            listed = browser.find_element(By.CSS_SELECTOR, f"option[value='{sid}']").text
            assert listed.endswith(f"({filled['cursor']}/{filled['steps']})"), listed
            # a reference from a region of the current texture (the faces just filled)
            assert paint(0, 0) > 0
            from selenium.webdriver.support.ui import Select

            Select(browser.find_element(By.ID, "refsource")).select_by_value("texture")
            browser.find_element(By.ID, "refname").clear()
            browser.find_element(By.ID, "refname").send_keys("retexture")
            browser.find_element(By.ID, "reference").click()
            wait.until(lambda d: d.find_element(By.ID, "brush").get_attribute("value")
                       == "retexture")  # picked for the next fills once made
            made = httpx.get(f"{base}/api/sessions/{sid}").json()["session"]
            assert "retexture" in made["brushes"] and made["cursor"] == filled["cursor"]
            saved = json.loads((store / "sessions" / sid / "session.json").read_text())
            assert saved["brushes"]["retexture"]["params"]["source"] == "mesh"  # not the view's
            browser.find_element(By.ID, "undo").click()
            wait.until(lambda d: "undo done" in d.find_element(By.ID, "status").text)
            state = httpx.get(f"{base}/api/sessions/{sid}").json()["session"]
            assert state["cursor"] == before["cursor"] and state["can_redo"]
            browser.find_element(By.ID, "export").click()
            link = wait.until(lambda d: d.find_elements(By.CSS_SELECTOR, "#download a"))[0]
            glb = httpx.get(link.get_attribute("href"))
            assert glb.status_code == 200 and glb.content[:4] == b"glTF"
            # an address with #session=ID opens that session with no click
            browser.get("about:blank")
            browser.get(f"{base}/#session={sid}")
            wait.until(lambda d: d.execute_script(loaded) == sid)
            assert browser.find_element(By.ID, "sessions").get_attribute("value") == sid
            # a mesh of one's own: upload, a session of it opens and its mesh is shown
            from tests.apps.scenes import bumpy_ball

            obj = folder / "mine.obj"
            obj.write_text(_obj_text(bumpy_ball(resolution=5)))
            browser.find_element(By.ID, "file").send_keys(str(obj))
            browser.find_element(By.ID, "upload").click()
            wait.until(lambda d: d.execute_script(loaded) not in (None, sid))
            opened = browser.execute_script(loaded)
            mine = httpx.get(f"{base}/api/sessions/{opened}").json()["session"]
            assert mine["mesh"].startswith("upload-") and mine["opened"]
            errors = [
                e
                for e in browser.get_log("browser")
                if e["level"] == "SEVERE" and "favicon" not in e["message"]
            ]
            assert not errors, errors
    finally:
        browser.quit()


def test_the_page_makes_references_from_a_rectangle_and_a_lasso_on_a_view_image(served, session):
    """In chromium: drag a rectangle on the view image, make a reference from it (its faces are
    those the view sees there), paint faces, fill them with it; the texture changes. Then draw
    a lasso (a diamond) and make a reference from it: its faces are those the view sees inside
    the diamond, not in its bounding box."""
    import httpx
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys
    from selenium.webdriver.support.ui import Select, WebDriverWait

    folder, store = served
    sid, _, _, app, _ = session
    browser = _chromium()
    try:
        with gloss_serve(folder, store) as (base, printed):
            before = httpx.get(f"{base}/api/sessions/{sid}/texture.png").content
            browser.get(f"{base}/#session={sid}")
            wait = WebDriverWait(browser, 90, poll_frequency=0.2)
            status = lambda d: d.find_element(By.ID, "status").text  # noqa: E731
            wait.until(lambda d: d.execute_script("return document.body.dataset.view") == VIEW)
            wait.until(lambda d: d.execute_script("return document.body.dataset.loaded") == sid)
            browser.execute_script(
                f"document.getElementById('params').value = '{json.dumps(FAST)}';")
            # a drag of 80 x 60 px of the page about the image's centre: in pixels of the 192 px
            # image, 80 and 60 times 192 over the width it is shown at
            image = browser.find_element(By.ID, "viewregion")
            browser.execute_script("arguments[0].scrollIntoView({block: 'center'});", image)
            (ActionChains(browser).move_to_element_with_offset(image, -40, -30).click_and_hold()
             .move_by_offset(40, 30).move_by_offset(40, 30).release().perform())
            shown = browser.find_element(By.ID, "region").text
            rect = [int(v) for v in shown.split(" (")[0].split(", ")]
            scale = 192 / browser.execute_script("return arguments[0].clientWidth;", image)
            assert abs(rect[2] - rect[0] - 80 * scale) <= 3, (shown, scale)
            assert abs(rect[3] - rect[1] - 60 * scale) <= 3, (shown, scale)
            assert abs((rect[0] + rect[2]) / 2 - 96) <= 3, shown  # about the centre
            browser.find_element(By.ID, "refname").clear()
            browser.find_element(By.ID, "refname").send_keys("boxed_page")
            browser.find_element(By.ID, "regionref").click()
            wait.until(lambda d: d.find_element(By.ID, "brush").get_attribute("value")
                       == "boxed_page" or "failed" in status(d) or "error" in status(d))
            assert "brush done" in status(browser), status(browser) + "".join(printed)
            assert browser.find_element(By.ID, "region").text == "no region"
            canvas = browser.find_element(By.CSS_SELECTOR, "#view canvas")
            browser.execute_script("document.getElementById('radius').value = '0.05';")
            (ActionChains(browser).key_down(Keys.SHIFT).move_to_element_with_offset(canvas, 0, 0)
             .click_and_hold().move_by_offset(30, 10).release().key_up(Keys.SHIFT).perform())
            count = int(browser.find_element(By.ID, "count").text)
            assert count > 0, "shift + drag selected no face"
            browser.find_element(By.ID, "fill").click()
            wait.until(lambda d: "fill done" in status(d) or "failed" in status(d))
            assert "fill done" in status(browser), status(browser) + "".join(printed)
            state = httpx.get(f"{base}/api/sessions/{sid}").json()["session"]
            after = httpx.get(f"{base}/api/sessions/{sid}/texture.png").content
            # a lasso: a diamond of half-diagonal 40 px of the page about the image's centre,
            # drawn in 4 x 10 moves of the pointer
            Select(browser.find_element(By.ID, "regionmode")).select_by_value("lasso")
            assert browser.find_element(By.ID, "region").text == "no region"
            draw = (ActionChains(browser, duration=20)
                    .move_to_element_with_offset(image, 0, -40).click_and_hold())
            for dx, dy in [(4, 4), (-4, 4), (-4, -4), (4, -4)]:
                for _ in range(10):
                    draw = draw.move_by_offset(dx, dy)
            draw.release().perform()
            shown = browser.find_element(By.ID, "region").text
            assert shown.startswith("lasso of ") and int(shown.split()[2]) >= 30, shown
            browser.find_element(By.ID, "refname").clear()
            browser.find_element(By.ID, "refname").send_keys("lassoed_page")
            browser.find_element(By.ID, "regionref").click()
            wait.until(lambda d: d.find_element(By.ID, "brush").get_attribute("value")
                       == "lassoed_page" or "failed" in status(d) or "error" in status(d))
            assert "brush done" in status(browser), status(browser) + "".join(printed)
            assert browser.find_element(By.ID, "region").text == "no region"
    finally:
        browser.quit()
    assert state["history"][-1]["brush"] == "boxed_page"
    assert state["history"][-1]["faces"] == count
    assert np.any(_pixels(before) != _pixels(after))
    # the brush's faces are those the view sees in the rectangle the page showed (rounded)
    saved = json.loads((store / "sessions" / sid / "session.json").read_text())
    faces = np.loadtxt(store / saved["brushes"]["boxed_page"]["params"]["faces"], dtype=np.int64,
                       ndmin=1)
    inner = _faces_seen(app, sid, [rect[0] + 1, rect[1] + 1, rect[2] - 1, rect[3] - 1])
    outer = _faces_seen(app, sid, [rect[0] - 1, rect[1] - 1, rect[2] + 1, rect[3] + 1])
    assert set(inner) <= set(faces) <= set(outer) and len(inner) > 20
    # the lasso's faces: those the view sees inside the diamond (32 px of the image from the
    # centre when shown at 240 px), give or take 3 px, and not the corners of its bounding box
    lassoed = np.loadtxt(store / saved["brushes"]["lassoed_page"]["params"]["faces"],
                         dtype=np.int64, ndmin=1)
    r = 40 * scale
    inner = _faces_seen(app, sid, _diamond(96, 96, r - 3, 4)[1])
    outer = _faces_seen(app, sid, _diamond(96, 96, r + 3, 4)[1])
    box = _faces_seen(app, sid, [96 - r, 96 - r, 96 + r, 96 + r])
    assert set(inner) <= set(lassoed) <= set(outer) and len(inner) > 20
    assert len(set(box) - set(outer)) > 10


def test_the_page_fills_a_tenth_of_the_fish_from_a_reference_it_picked(tmp_path, monkeypatch):
    """Issue 12's check on the fish (the stand-in model and view of the tiny DAG): in chromium,
    paint about 10% of the faces, make a reference from faces the view sees, fill; the texels of
    the filled faces change and no other; undo restores the texture byte for byte."""
    import httpx
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys
    from selenium.webdriver.support.ui import WebDriverWait

    monkeypatch.setenv("GLOSS_SLOT_DIR", str(tmp_path / "slots"))
    (tmp_path / "dag.yaml").write_text(FISH_DAG)
    browser = _chromium()
    try:
        with gloss_serve(tmp_path, tmp_path / "store") as (base, printed):
            created = httpx.post(f"{base}/api/sessions", json={"mesh": "fish"}).json()
            sid = created["session"]["id"]
            wait_job(base, sid, created["job"])
            # a first fill (over HTTP), so that there is a texture to compare with and undo to
            first = httpx.post(f"{base}/api/sessions/{sid}/fill",
                               json={"faces": list(range(200)), "params": FAST}).json()
            wait_job(base, sid, first["job"])
            before = httpx.get(f"{base}/api/sessions/{sid}/texture.png").content
            browser.get(f"{base}/#session={sid}")
            wait = WebDriverWait(browser, 120, poll_frequency=0.2)
            status = lambda d: d.find_element(By.ID, "status").text  # noqa: E731
            wait.until(lambda d: d.execute_script("return document.body.dataset.loaded") == sid)
            browser.execute_script(
                f"document.getElementById('params').value = '{json.dumps(FAST)}';")
            canvas = browser.find_element(By.CSS_SELECTOR, "#view canvas")

            def paint(radius, x, y, dx, dy):  # shift + drag from (x, y) off the canvas centre
                browser.execute_script(f"document.getElementById('radius').value = '{radius}';")
                (ActionChains(browser).key_down(Keys.SHIFT)
                 .move_to_element_with_offset(canvas, x, y).click_and_hold()
                 .move_by_offset(dx, dy).release().key_up(Keys.SHIFT).perform())
                return int(browser.find_element(By.ID, "count").text)

            assert paint(0.03, -40, 0, 10, 5) > 0, "shift + drag selected no face"
            browser.find_element(By.ID, "reference").click()
            wait.until(lambda d: "brush done" in status(d) or "failed" in status(d))
            assert "brush done" in status(browser), status(browser) + "".join(printed)
            assert browser.find_element(By.ID, "count").text == "0"
            count = paint(0.17, -30, -30, 60, 60)
            faces = 14208
            assert 0.07 * faces < count < 0.14 * faces, f"{count} of {faces} faces painted"
            browser.find_element(By.ID, "fill").click()
            wait.until(lambda d: "fill done" in status(d) or "failed" in status(d))
            assert "fill done" in status(browser), status(browser) + "".join(printed)
            state = httpx.get(f"{base}/api/sessions/{sid}").json()["session"]
            assert state["history"][-1]["faces"] == count
            assert state["history"][-1]["brush"] == "reference"
            after = httpx.get(f"{base}/api/sessions/{sid}/texture.png").content
            browser.find_element(By.ID, "undo").click()
            wait.until(lambda d: "undo done" in status(d))
            undone = httpx.get(f"{base}/api/sessions/{sid}/texture.png").content
    finally:
        browser.quit()
    # the texels of the painted faces changed and no other did; undo gives the texture back
    assert undone == before
    session = json.loads((tmp_path / "store" / "sessions" / sid / "session.json").read_text())
    painted = np.loadtxt(tmp_path / "store" / session["steps"][-1]["params"]["faces"],
                         dtype=np.int64, ndmin=1)
    assert len(painted) == count
    mesh = load_prepared(next((tmp_path / "store").glob("**/prepare_mesh/mesh"))).mesh
    changed = np.any(_pixels(before) != _pixels(after), axis=-1)
    selection = selection_from_faces(texel_map(mesh, changed.shape[0]), painted)
    assert changed[selection].mean() > 0.5
    assert not changed[~selection].any(), f"{changed[~selection].sum()} texels outside"


def test_deleting_a_session_unpins_its_runs(served, session):
    folder, store = served
    sid, *_ = session
    with _client(create_app(store, folder / "dag.yaml")) as client:
        keys = {s["key"] for s in client.get(f"/api/sessions/{sid}").json()["session"]["history"]}
        pins = json.loads((store / "pins.json").read_text())
        assert keys and all(pins[key] == f"gloss serve session {sid}" for key in keys)
        assert client.delete(f"/api/sessions/{sid}").json() == {"deleted": sid}
        assert client.get(f"/api/sessions/{sid}").status_code == 404
    pins = json.loads((store / "pins.json").read_text())
    assert not [note for note in pins.values() if sid in note]
    with _client(create_app(store, folder / "dag.yaml")) as client:
        assert sid not in {s["id"] for s in client.get("/api/sessions").json()["sessions"]}


def test_sessions_share_a_capped_number_of_worker_processes(served, monkeypatch):
    import stages.apps.sessions as sessions

    monkeypatch.setattr(sessions, "IDLE_S", 0.5)  # a session's idle queue thread ends soon
    folder, store = served
    app = create_app(store, folder / "dag.yaml", max_workers=1)
    manager = app.app.state.manager
    with _client(app) as client:
        created = [client.post("/api/sessions", json={"mesh": "ball"}).json() for _ in range(2)]
        most = 0
        while any(manager.busy(c["session"]["id"]) for c in created):
            live = [w for w in manager._workers.values() if w.process is not None]
            most = max(most, len(live))
            time.sleep(0.05)
        for c in created:
            job = client.get(f"/api/sessions/{c['session']['id']}/jobs/{c['job']}").json()
            assert job["state"] == "done", job
        assert most == 1  # one child at a time: each open stopped the idle one before it
        end = time.monotonic() + 10
        while manager._threads and time.monotonic() < end:
            time.sleep(0.1)
        assert not manager._threads  # idle sessions hold no thread
        # a new job of an idle session starts its thread again
        sid = created[0]["session"]["id"]
        job = _wait(client, sid, client.post(f"/api/sessions/{sid}/undo").json()["job"])
        assert job["state"] == "failed" and job["error"] == "nothing to undo"


def test_a_spare_worker_waits_for_the_next_session_and_counts_against_the_cap(
        served, monkeypatch):
    import stages.apps.sessions as sessions

    monkeypatch.setattr(sessions, "SPARE_IDLE_S", 0.3)
    folder, store = served

    def spare_pid(manager, timeout=10.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            spare = manager._spare
            process = spare.process if spare is not None else None
            if process is not None:
                return process.pid
            time.sleep(0.05)
        return None

    app = create_app(store, folder / "dag.yaml", max_workers=2)
    manager = app.app.state.manager
    assert manager._spare is None  # nothing starts before the server does
    with _client(app) as client:
        first = spare_pid(manager)
        assert first is not None  # started with the server, before any session
        created = client.post("/api/sessions", json={"mesh": "ball"}).json()
        sid = created["session"]["id"]
        assert _wait(client, sid, created["job"])["state"] == "done"
        assert manager._workers[sid].process.pid == first  # the session took the spare
        second = spare_pid(manager)  # another once idle: one session + the spare = the cap
        assert second not in (None, first)
        other = client.post("/api/sessions", json={"mesh": "ball"}).json()
        assert _wait(client, other["session"]["id"], other["job"])["state"] == "done"
        assert manager._workers[other["session"]["id"]].process.pid == second
        time.sleep(1.0)  # idle, but two sessions hold the two children: no room for a spare
        assert manager._spare is None
    assert all(w.process is None for w in manager._workers.values())  # all stopped at close


def test_a_worker_started_before_the_server_is_its_spare(served):
    from stages.apps.sessions import SPARE_NAME, Worker

    folder, store = served
    early = Worker(SPARE_NAME)
    early.ready()  # as `gloss serve` does first, before it imports the server
    pid = early.process.pid
    app = create_app(store, folder / "dag.yaml", max_workers=1, spare=early)
    manager = app.app.state.manager
    with _client(app) as client:
        created = client.post("/api/sessions", json={"mesh": "ball"}).json()
        sid = created["session"]["id"]
        assert _wait(client, sid, created["job"])["state"] == "done"
        assert manager._workers[sid].process.pid == pid  # the session took that very child
        assert manager._spare is None  # and, at the cap of one, no other was started
    assert early.process is None  # stopped with the server


def test_gloss_serve_starts_its_spare_before_the_server_and_stops_it_at_exit(
        served, monkeypatch, capsys):
    import argparse

    import stages.apps.serve as serve
    from stages.apps.serve_command import register

    folder, store = served
    seen = {}

    def fake_create_app(*args, spare=None, **kwargs):  # the server refuses to start
        seen["spare"], seen["alive"] = spare, spare.process.is_alive()
        raise ValueError("refused for the test")

    monkeypatch.setattr(serve, "create_app", fake_create_app)
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(), argparse.ArgumentParser(add_help=False))
    args = parser.parse_args(["serve", "--dag", str(folder / "dag.yaml")])
    args.store = str(store)
    assert args.fn(args) == 2
    assert seen["alive"]  # a running child was handed to the server as it was made
    assert seen["spare"].process is None  # and stopped when the command ended
    assert "refused for the test" in capsys.readouterr().err


def _obj_text(mesh) -> str:
    """The mesh as OBJ text with its UVs."""
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in mesh.vertices]
    lines += [f"vt {u:.6f} {v:.6f}" for u, v in mesh.uv]
    lines += ["f " + " ".join(f"{i + 1}/{i + 1}" for i in face) for face in mesh.faces]
    return "\n".join(lines) + "\n"


def test_an_uploaded_mesh_is_checked_stored_and_filled(served):
    from tests.apps.scenes import bumpy_ball

    folder, store = served
    mesh = bumpy_ball(resolution=6)
    data = _obj_text(mesh).encode()
    app = create_app(store, folder / "dag.yaml")
    with _client(app) as client:
        reply = client.post("/api/uploads?name=ball.obj", content=data)
        assert reply.status_code == 201, reply.text
        upload = reply.json()
        assert upload["faces"] == len(mesh.faces) and upload["uv"] is True
        assert upload["mesh"] == f"upload-{upload['upload'][:12]}"
        stored = store / "uploads" / upload["upload"] / "ball.obj"
        assert stored.read_bytes() == data
        again = client.post("/api/uploads?name=ball.obj", content=data).json()
        assert again == upload  # the same bytes: the same upload
        created = client.post("/api/sessions", json={"upload": upload["upload"]})
        assert created.status_code == 201, created.text
        sid = created.json()["session"]["id"]
        assert _wait(client, sid, created.json()["job"])["state"] == "done"
        state = client.get(f"/api/sessions/{sid}").json()["session"]
        assert state["mesh"] == upload["mesh"] and state["faces"] == len(mesh.faces)
        working = client.get(f"/api/sessions/{sid}/mesh.json").json()
        assert len(working["faces"]) == len(mesh.faces)
        early = client.post(f"/api/sessions/{sid}/brush",
                            json={"name": "t", "faces": [0, 1], "source": "texture"})
        job = _wait(client, sid, early.json()["job"])
        assert job["state"] == "failed" and "no texture yet" in job["error"], job
        fill = client.post(f"/api/sessions/{sid}/fill",
                           json={"faces": list(range(30)), "params": FAST})
        assert _wait(client, sid, fill.json()["job"])["state"] == "done"
        alpha = _pixels(client.get(f"/api/sessions/{sid}/alpha.png").content)
        assert (alpha > 0).any()
    # a new server over the store lists the upload's session with its history
    with _client(create_app(store, folder / "dag.yaml")) as client:
        listed = {s["id"]: s for s in client.get("/api/sessions").json()["sessions"]}
        assert listed[sid]["mesh"] == upload["mesh"] and listed[sid]["cursor"] == 1


def test_a_job_sends_the_key_of_each_run_as_it_starts(tmp_path, monkeypatch):
    """In a fresh store only prepare_mesh's key is known before the job runs (train's follows
    from its output); the key of every run that computes still reaches the server, so that its
    progress does (an upload's opening trains)."""
    from stages.apps.sessions import run_job

    monkeypatch.setenv("GLOSS_SLOT_DIR", str(tmp_path / "slots"))
    (tmp_path / "dag.yaml").write_text(DAG)

    class Pipe(list):
        send = list.append

    sent = Pipe()
    run_job({"dag": str(tmp_path / "dag.yaml"), "dag_name": "keys", "store": str(tmp_path / "s"),
             "mesh": "ball", "upload": None, "targets": ["train", "make_brush"],
             "instances": [], "pinned": False}, sent)
    kinds = [kind for kind, _ in sent]
    assert kinds[0] == "keys" and kinds[-1] == "done", sent
    first = sent[0][1]
    assert set(first) == {"prepare_mesh@ball"}
    streamed = {node: key for kind, keys in sent[1:-1] if kind == "keys"
                for node, key in keys.items()}
    assert {"train@ball", "views@ball", "make_brush@ball"} <= set(streamed)
    assert not set(streamed) & set(first)  # each key once
    assert sent[-1][1]["train"]["key"] == streamed["train@ball"]


def test_hostile_uploads_are_refused_and_leave_nothing(served):
    import os

    folder, store = served
    before = sorted((store / "uploads").iterdir()) if (store / "uploads").is_dir() else []
    from tests.apps.scenes import bumpy_ball

    obj = _obj_text(bumpy_ball(resolution=4)).encode()
    app = create_app(store, folder / "dag.yaml", max_upload=64 * 1024, upload_seconds=0.1)
    cases = [
        ("?name=../evil.obj", obj, 422, "name"),
        ("?name=sub/evil.obj", obj, 422, "name"),
        ("?name=evil.exe", obj, 422, "name"),
        ("?name=.obj", obj, 422, "name"),
        ("", obj, 422, "name"),
        ("?name=empty.obj", b"", 422, "body"),
        ("?name=huge.obj", b"v 0 0 0\n" * 20000, 413, None),
        ("?name=slow.obj", obj, 422, "body"),  # not parsed within 0.1 s
    ]
    with _client(app) as client:
        for query, body, status, field in cases:
            reply = client.post(f"/api/uploads{query}", content=body)
            assert reply.status_code == status, (query, reply.text)
            assert reply.json()["field"] == field, (query, reply.json())
        assert "within 0.1 s" in client.post("/api/uploads?name=slow.obj", content=obj).text
        both = client.post("/api/sessions", json={"mesh": "ball", "upload": "0" * 32})
        assert both.status_code == 422 and "either mesh" in both.json()["error"]
        unknown = client.post("/api/sessions", json={"upload": "0" * 32})
        assert unknown.status_code == 404 and unknown.json()["field"] == "upload"
    with _client(create_app(store, folder / "dag.yaml")) as client:
        junk = client.post("/api/uploads?name=junk.obj", content=os.urandom(4096))
        assert junk.status_code == 422 and "not an OBJ file" in junk.json()["error"]
        assert str(store) not in junk.json()["error"]  # no path of the server's machine
    after = sorted((store / "uploads").iterdir()) if (store / "uploads").is_dir() else []
    assert after == before
