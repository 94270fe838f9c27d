"""`gloss serve` in the background for the scripts that picture it (`serve_page.py`,
`blender_panel.py`)."""

from __future__ import annotations

import contextlib
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


@contextlib.contextmanager
def gloss_serve(dag: Path, store: Path):
    """`gloss serve` on a free loopback port, until it answers: its base URL; stopped after."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    base = f"http://127.0.0.1:{port}"
    server = subprocess.Popen([sys.executable, "-m", "pipeline.cli", "serve", "--dag", str(dag),
                               "--store", str(store), "--port", str(port)], cwd=REPO)
    try:
        end = time.monotonic() + 60
        while True:
            try:
                urllib.request.urlopen(f"{base}/api/health", timeout=2)
                break
            except OSError:
                if time.monotonic() > end or server.poll() is not None:
                    raise SystemExit("gloss serve did not start") from None
                time.sleep(0.3)
        yield base
    finally:
        server.terminate()
        try:
            server.wait(timeout=20)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()
