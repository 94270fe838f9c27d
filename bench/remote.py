"""The remote cache's transfers: push a finished store's runs to an S3 server and pull them into
a fresh store, one blob at a time and `TRANSFERS` at a time.

    python bench/remote.py --store STORE [--dag dags/smoke.yaml] [--latency-ms 0 30]

The S3 server is moto's (`pip install -e '.[dev]'`), in a process of its own on loopback, so a
request costs what a local Python server costs, not the round trip of a real bucket over a
network. `--latency-ms` models that round trip: each call the remote makes on the filesystem
(exists, size, put, get, move, read, write) first sleeps that long, as a request waiting on the
network does (0: the local server as it is). For each latency and setting (1 and `TRANSFERS`)
the runs go to a fresh bucket and come back into a fresh store; the pulled store is checked
(`Store.verify`) and every run must be restored. Progress on stdout; the last line is one JSON
object {runs, blobs, bytes, "<latency> ms": {push_s: {1, N}, pull_s: {1, N}, push_speedup,
pull_speedup}, ...}.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from pipeline.dag import load_dag  # noqa: E402
from pipeline.remote import TRANSFERS, Remote  # noqa: E402
from pipeline.runner import Runner  # noqa: E402
from pipeline.store import Store  # noqa: E402

LATENT = ("exists", "isfile", "size", "put_file", "get_file", "mv", "cat_file", "pipe_file")


def with_latency(remote: Remote, seconds: float) -> Remote:
    """The remote, each of its filesystem calls made to wait `seconds` first (a round trip)."""
    def delayed(call):
        def wrapped(*args, **kw):
            time.sleep(seconds)
            return call(*args, **kw)
        return wrapped

    for name in LATENT:
        setattr(remote.fs, name, delayed(getattr(remote.fs, name)))
    return remote


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--store", required=True, help="a store where the DAG has run")
    parser.add_argument("--dag", default=str(REPO / "dags" / "smoke.yaml"))
    parser.add_argument("--latency-ms", type=float, nargs="+", default=[0.0, 30.0])
    args = parser.parse_args()
    import fsspec

    store = Store(args.store)
    dag = load_dag(args.dag, store.declarations_path)
    keys = [s.node.key for s in Runner(dag, store).status() if s.state == "cached"]
    if not keys:
        sys.exit(f"{args.store} holds no finished run of {args.dag}: run the DAG there first")
    port = free_port()
    server = subprocess.Popen([sys.executable, "-m", "moto.server", "-p", str(port)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    result: dict = {}
    try:
        with tempfile.TemporaryDirectory() as tmp:
            os.environ.update({"AWS_ENDPOINT_URL": f"http://127.0.0.1:{port}",
                               "AWS_ACCESS_KEY_ID": "bench", "AWS_SECRET_ACCESS_KEY": "bench",
                               "AWS_DEFAULT_REGION": "us-east-1", "AWS_CONFIG_FILE":
                               f"{tmp}/none", "AWS_SHARED_CREDENTIALS_FILE": f"{tmp}/none"})
            os.environ.pop("AWS_PROFILE", None)
            s3 = fsspec.filesystem("s3", skip_instance_cache=True)
            for _ in range(100):  # the server's start
                try:
                    s3.ls("")
                    break
                except Exception:
                    time.sleep(0.1)
            for latency in args.latency_ms:
                push_s, pull_s = {}, {}
                for transfers in (1, TRANSFERS):
                    bucket = f"bench-{uuid.uuid4().hex[:12]}"
                    s3.mkdir(bucket)
                    url = f"s3://{bucket}/cache"
                    start = time.perf_counter()
                    pushed = with_latency(Remote(url, transfers), latency / 1000).push(store,
                                                                                        keys)
                    push_s[transfers] = round(time.perf_counter() - start, 2)
                    fresh = Store(Path(tmp) / f"pulled-{latency}-{transfers}")
                    remote = with_latency(Remote(url, transfers), latency / 1000)
                    start = time.perf_counter()
                    missing = Runner(load_dag(args.dag, fresh.declarations_path), fresh,
                                     remote=remote).pull()
                    pull_s[transfers] = round(time.perf_counter() - start, 2)
                    assert not missing and not remote.pulled.problems, remote.pulled.problems
                    assert fresh.verify() == [], "the pulled store does not verify"
                    result.update(runs=pushed.runs, blobs=pushed.blobs, bytes=pushed.bytes)
                    print(f"latency {latency:g} ms, transfers {transfers}: pushed "
                          f"{pushed.counts()} in {push_s[transfers]} s, pulled "
                          f"{remote.pulled.counts()} in {pull_s[transfers]} s", flush=True)
                result[f"{latency:g} ms"] = {
                    "push_s": push_s, "pull_s": pull_s,
                    "push_speedup": round(push_s[1] / push_s[TRANSFERS], 2),
                    "pull_speedup": round(pull_s[1] / pull_s[TRANSFERS], 2)}
    finally:
        server.terminate()
        server.wait()
    print(json.dumps(result))


if __name__ == "__main__":
    main()
