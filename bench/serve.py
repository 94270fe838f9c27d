"""`gloss serve` responsiveness: a real server (uvicorn, in its own process) over a store.

Opens a session, then fills about `--fraction` of the mesh's faces (a patch around one face)
while `--clients` clients each hold the session's WebSocket and send a trivial request
(`GET /api/sessions/ID`) every `--interval` seconds. Prints the seconds from the fill request
to its first progress event (the bar opening with its total, once the fill is planned), to the
first event with a batch done, and to its `done` event, the p50 / p95 latency of the trivial
requests while the fill ran, and how many clients saw the fill finish, as one JSON line.
With `--upload FILE` the session is of that mesh file, uploaded first (`POST /api/uploads`):
`open_s` is then the DAG's stages run on a mesh the store has never seen, `upload_s` the
upload and its check.

    python bench/serve.py [--dag DAG --mesh ID | --upload FILE] [--store PATH] [--fraction 0.1]
                          [--clients 4] [--interval 0.25] [--params JSON] [--pause SECONDS]
                          [--arrive SECONDS]

Without --store the store is a fresh temporary one (with `--store`, e.g. make demo's `artifacts`,
the session opens from its runs, and a fill it has made before is restored: `fill_computed` is
then false). Without --dag it uses the tiny DAG of the tests (a 1200-face
ball, a random tiny model) with few sampler steps, so it measures the server and the run
machinery more than the model.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]

TINY_DAG = """
name: bench-serve
seed: 3
stages_package: tests.apps.stages
meshes:
  - id: ball
    generate: {size: 64}
stages:
  prepare_mesh: {}
  train: {}
  make_brush: {params: {source: mesh, patches: 8, resolution: 16}}
"""
TINY_PARAMS = {"steps": 4, "sync_steps": 2, "renoise_steps": 4, "turntable_frames": 1}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_job(client, base: str, sid: str, job: str, timeout: float = 600) -> dict:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        state = client.get(f"{base}/api/sessions/{sid}/jobs/{job}").json()
        if state["state"] not in ("queued", "running"):
            return state
        time.sleep(0.1)
    raise SystemExit(f"job {job} did not finish in {timeout} s")


def _patch(mesh: dict, fraction: float) -> list[int]:
    """About `fraction` of the faces: those nearest to face 0's centre."""
    vertices, faces = np.asarray(mesh["vertices"]), np.asarray(mesh["faces"])
    centres = vertices[faces].mean(axis=1)
    order = np.argsort(np.linalg.norm(centres - centres[0], axis=1))
    return [int(f) for f in order[: max(1, round(fraction * len(faces)))]]


def main() -> None:
    import httpx
    from websockets.sync.client import connect

    ap = argparse.ArgumentParser()
    ap.add_argument("--dag", type=Path, help="DAG file (default: the tests' tiny DAG)")
    ap.add_argument("--mesh", default="ball", help="mesh id of the DAG")
    ap.add_argument("--upload", type=Path, help="a mesh file to upload and open instead")
    ap.add_argument("--fraction", type=float, default=0.1, help="share of faces to fill")
    ap.add_argument("--clients", type=int, default=4, help="clients while the fill runs")
    ap.add_argument(
        "--interval", type=float, default=0.25, help="seconds between a client's trivial requests"
    )
    ap.add_argument("--params", help="fill parameters as JSON (default: few steps on the tiny DAG)")
    ap.add_argument(
        "--pause",
        type=float,
        default=0.0,
        help="seconds between the session's opening and the fill (an artist selecting faces)",
    )
    ap.add_argument(
        "--arrive",
        type=float,
        default=0.0,
        help="seconds between the server answering and the session's opening (an artist "
        "opening the page and picking a mesh; 0: at once, the worst case)",
    )
    ap.add_argument(
        "--store", type=Path, help="store to serve (default: a fresh one; e.g. make demo's)"
    )
    args = ap.parse_args()
    params = json.loads(args.params) if args.params else ({} if args.dag else TINY_PARAMS)

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        dag = args.dag
        if dag is None:
            dag = root / "dag.yaml"
            dag.write_text(TINY_DAG)
        port = _free_port()
        base = f"http://127.0.0.1:{port}"
        server = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "pipeline.cli",
                "serve",
                "--dag",
                str(dag),
                "--store",
                str(args.store or root / "store"),
                "--port",
                str(port),
            ],
            stdout=subprocess.DEVNULL,
            env={**os.environ, "PYTHONPATH": str(REPO)},
            cwd=REPO,
        )
        try:
            client = httpx.Client(timeout=30)
            while True:
                try:
                    client.get(f"{base}/api/health")
                    break
                except httpx.TransportError:
                    if server.poll() is not None:
                        raise SystemExit("gloss serve did not start") from None
                    time.sleep(0.2)
            time.sleep(args.arrive)  # an artist opening the page
            # 1. open a session (runs or restores the DAG's mesh, model and brush)
            upload_s, session = None, {"mesh": args.mesh}
            if args.upload:
                start = time.perf_counter()
                sent = client.post(f"{base}/api/uploads", params={"name": args.upload.name},
                                   content=args.upload.read_bytes(), timeout=120)
                if sent.status_code != 201:
                    raise SystemExit(f"the upload was refused: {sent.text}")
                upload_s, session = time.perf_counter() - start, {"upload": sent.json()["upload"]}
            start = time.perf_counter()
            created = client.post(f"{base}/api/sessions", json=session).json()
            sid = created["session"]["id"]
            opened = _wait_job(client, base, sid, created["job"], timeout=3600)
            if opened["state"] != "done":
                raise SystemExit(f"opening the session failed: {opened.get('error')}")
            open_s = time.perf_counter() - start
            time.sleep(args.pause)  # an artist selecting faces
            faces = _patch(client.get(f"{base}/api/sessions/{sid}/mesh.json").json(), args.fraction)

            # 2. clients: a WebSocket each, and trivial requests in a loop while the fill runs
            ws_url = f"ws://127.0.0.1:{port}/api/sessions/{sid}/events"
            latencies: list[float] = []
            saw_done = [False] * args.clients
            fill_done = threading.Event()
            first_progress: list[float] = []
            first_batch: list[float] = []  # the first progress event with work done
            computed: list[int] = []  # runs the fill computes (none: restored from the store)
            t0 = [0.0]

            def watch(i: int) -> None:
                with connect(ws_url) as ws:
                    ws.recv()  # the state
                    ready.release()
                    while not saw_done[i]:
                        event = json.loads(ws.recv(timeout=600))
                        if event.get("kind") != "fill":
                            continue
                        if event["type"] == "runs":
                            computed.append(len(event["runs"]))
                        if event["type"] == "progress" and not first_progress:
                            first_progress.append(time.perf_counter() - t0[0])
                        if (event["type"] == "progress" and event.get("done") and
                                not first_batch):
                            first_batch.append(time.perf_counter() - t0[0])
                        if event["type"] in ("done", "failed", "cancelled"):
                            saw_done[i] = event["type"] == "done"
                            fill_done.set()
                            return

            def poke() -> None:
                with httpx.Client(timeout=30) as own:
                    while not fill_done.is_set():
                        t = time.perf_counter()
                        own.get(f"{base}/api/sessions/{sid}")
                        latencies.append(time.perf_counter() - t)
                        time.sleep(args.interval)

            ready = threading.Semaphore(0)
            watchers = [threading.Thread(target=watch, args=(i,)) for i in range(args.clients)]
            for thread in watchers:
                thread.start()
            for _ in watchers:
                ready.acquire()
            t0[0] = time.perf_counter()
            job = client.post(
                f"{base}/api/sessions/{sid}/fill", json={"faces": faces, "params": params}
            ).json()["job"]
            pokers = [threading.Thread(target=poke) for _ in range(args.clients)]
            for thread in pokers:
                thread.start()
            result = _wait_job(client, base, sid, job)
            done_s = time.perf_counter() - t0[0]
            for thread in watchers + pokers:
                thread.join(timeout=60)
            if result["state"] != "done":
                raise SystemExit(f"the fill failed: {result.get('error')}")
        finally:
            server.terminate()
            server.wait(timeout=30)

    ms = np.array(latencies) * 1000
    figures = {
        "bench": "serve",
        "dag": str(args.dag or "tests' tiny DAG"),
        "upload": args.upload.name if args.upload else None,
        "upload_s": round(upload_s, 2) if upload_s is not None else None,
        "faces": len(faces),
        "open_s": round(open_s, 2),
        "arrive_s": args.arrive,
        "pause_s": args.pause,
        "first_progress_s": round(first_progress[0], 2) if first_progress else None,
        "first_batch_s": round(first_batch[0], 2) if first_batch else None,
        "fill_done_s": round(done_s, 2),
        "fill_computed": bool(computed and max(computed)),  # false: a cache hit, not a fill
        "trivial_requests": len(latencies),
        "trivial_p50_ms": round(float(np.percentile(ms, 50)), 1) if len(ms) else None,
        "trivial_p95_ms": round(float(np.percentile(ms, 95)), 1) if len(ms) else None,
        "clients": args.clients,
        "request_interval_s": args.interval,
        "clients_saw_done": sum(saw_done),
    }
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
