"""What the `gloss serve` tests and the Blender add-on's test share: the tiny DAG they serve (the
`gloss fill` test's), fast fill parameters, and the real server in a subprocess."""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

DAG = """
name: fills
seed: 3
stages_package: tests.apps.stages
meshes:
  - id: ball
    generate: {size: 48}
stages:
  prepare_mesh: {}
  train: {}
  delight: {}
  views: {}
  make_brush: {params: {source: view, patches: 4, resolution: 16, min_known: 0.5}}
"""

# A fast fill: few sampler steps and cameras, no blending margin (so that exactly the selection
# may change), a one-frame before/after clip.
FAST = {
    "steps": 2,
    "sync_steps": 1,
    "renoise_steps": 2,
    "camera_density": 1.0,
    "batch_targets": 32,
    "blend_margin": 0,
    "turntable_frames": 1,
}
FACES_A = list(range(0, 24))
FACES_B = list(range(600, 624))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def gloss_serve(folder, store, host="127.0.0.1"):
    """The real server (`gloss serve`, uvicorn) in a subprocess: (base URL, its first lines)."""
    import httpx

    port = free_port()
    argv = ["serve", "--dag", str(folder / "dag.yaml"), "--store", str(store), "--host", host]
    server = subprocess.Popen(
        [sys.executable, "-m", "pipeline.cli", *argv, "--port", str(port)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        cwd=ROOT,
    )
    lines: list[str] = []  # all it prints, read as it comes (a full pipe would block it)
    reader = threading.Thread(target=lambda: lines.extend(server.stdout), daemon=True)
    reader.start()
    try:
        base = f"http://127.0.0.1:{port}"
        end = time.monotonic() + 30
        while True:
            try:
                httpx.get(f"{base}/", timeout=2)
                break
            except httpx.TransportError:
                assert time.monotonic() < end and server.poll() is None, "".join(lines)
                time.sleep(0.2)
        yield base, lines
    finally:
        server.terminate()
        server.wait(timeout=10)


# The fish of dags/assets (14208 faces) with the stand-in stages: the browser test's mesh.
FISH_DAG = """
name: fish-page
seed: 3
stages_package: tests.apps.stages
meshes:
  - id: fish
    generate: {size: 64, mesh: fish}
stages:
  prepare_mesh: {}
  train: {}
  views: {}
  make_brush: {params: {source: view, patches: 4, resolution: 16, min_known: 0.5}}
"""


def wait_job(base: str, sid: str, job: str, timeout: float = 120.0) -> dict:
    """Poll a job of a live server until it ends; it must end done."""
    import httpx

    end = time.monotonic() + timeout
    while time.monotonic() < end:
        state = httpx.get(f"{base}/api/sessions/{sid}/jobs/{job}").json()
        if state["state"] not in ("queued", "running"):
            assert state["state"] == "done", state
            return state
        time.sleep(0.1)
    raise AssertionError(f"job {job} still running after {timeout} s")
