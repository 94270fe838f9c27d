"""The shared remote cache (issue 13, item 3): push, pull, restore before recompute, interrupted
transfers and bad URLs; against a folder remote and an S3 server (moto) started on loopback."""

from __future__ import annotations

import json
import shutil
import socket
import threading
import time
import uuid
from pathlib import Path

import pytest

from pipeline.dag import load_dag
from pipeline.executors import InlineExecutor
from pipeline.hashing import digest_bytes
from pipeline.remote import Remote, RemoteError
from pipeline.runner import Runner
from pipeline.store import Store

DAG = """
name: r
seed: 1
stages_package: tests.engine.stages
meshes:
  - {id: a, path: a.txt}
  - {id: b, path: b.txt}
stages:
  source: {}
  double: {}
  counted: {params: {record: executions.txt}}
"""
RUNS = 6  # source, double and counted for meshes a and b
# alpha, beta; their doubles; parts 0:alpha 1:alpha 0:beta 1:beta; ALPHAALPHA, BETABETA
BLOBS, BYTES = 10, 5 + 4 + 10 + 8 + 7 + 7 + 6 + 6 + 10 + 8


@pytest.fixture(scope="module")
def moto_endpoint():
    """An S3-compatible server (moto) on a free loopback port, for this module's tests."""
    server_module = pytest.importorskip(
        "moto.server", reason="moto[server] is not installed (pip install -e '.[dev]'); the S3 "
                              "remote tests need it")
    server = server_module.ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    yield f"http://{host}:{port}"
    server.stop()


def _s3_settings(monkeypatch: pytest.MonkeyPatch, tmp_path: Path, endpoint: str) -> None:
    """Point botocore at `endpoint` with dummy credentials, away from any real AWS config (the
    `gloss` subprocesses inherit it)."""
    for var, value in {"AWS_ENDPOINT_URL": endpoint, "AWS_ACCESS_KEY_ID": "testing",
                       "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1",
                       "AWS_CONFIG_FILE": str(tmp_path / "no-aws-config"),
                       "AWS_SHARED_CREDENTIALS_FILE": str(tmp_path / "no-aws-credentials")
                       }.items():
        monkeypatch.setenv(var, value)
    monkeypatch.delenv("AWS_PROFILE", raising=False)


@pytest.fixture(params=["folder", "s3"])
def remote_url(request, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> str:
    """A fresh, empty remote: a local folder, or a new bucket on the moto server."""
    monkeypatch.delenv("GLOSS_REMOTE", raising=False)
    if request.param == "folder":
        return str(tmp_path / "remote")
    endpoint = request.getfixturevalue("moto_endpoint")
    _s3_settings(monkeypatch, tmp_path, endpoint)
    import fsspec

    bucket = f"gloss-{uuid.uuid4().hex[:12]}"
    fsspec.filesystem("s3", skip_instance_cache=True).mkdir(bucket)
    return f"s3://{bucket}/cache"


@pytest.fixture
def renv(env):
    """The engine test environment with this module's DAG; runs execute in the test's folder
    (the `counted` stage appends to executions.txt there)."""
    env.write(DAG)
    return env


def _runner(env, store: Store, remote: Remote | None = None) -> Runner:
    return Runner(load_dag(env.dag_path), store, InlineExecutor(), remote=remote)


def _executions(env) -> list[str]:
    path = env.root / "executions.txt"
    return path.read_text().split() if path.exists() else []


def _remote_files(remote: Remote, folder: str) -> dict[str, bytes]:
    """The objects under one folder of the remote, by name."""
    found = remote.fs.find(f"{remote.root}/{folder}")
    return {Path(p).name: remote.fs.cat_file(p) for p in found}


def _run_here(env, store: Store, remote: Remote | None = None):
    """A run in the test's folder, where `counted` records its executions."""
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(env.root)
        return _runner(env, store, remote).run()


def _push_all(env, url: str) -> None:
    summary = _run_here(env, env.store)
    assert summary.ran == RUNS
    report = Remote(url).push(env.store, [n.key for n in summary.nodes])
    assert (report.runs, report.blobs, report.bytes) == (RUNS, BLOBS, BYTES)


# --- (a), (c): push, pull, restore -----------------------------------------------------------
def test_push_pull_and_run_restore_everything(renv, remote_url, tmp_path):
    summary = _run_here(renv, renv.store)
    assert summary.ran == RUNS and sorted(_executions(renv)) == ["a", "b"]

    proc = renv.gloss("push", "dag.yaml", "--remote", remote_url, check=True)
    assert (f"pushed {RUNS} runs ({BLOBS} blobs, {BYTES} bytes) to {remote_url}; 0 runs "
            "already there; 0 runs not finished here") in proc.stdout
    remote = Remote(remote_url)
    again = remote.push(renv.store, [n.key for n in summary.nodes])
    assert (again.runs, again.blobs, again.present) == (0, 0, RUNS)
    blobs = _remote_files(remote, "blobs")
    assert len(blobs) == BLOBS and all(digest_bytes(b) == d for d, b in blobs.items())
    assert len(_remote_files(remote, "runs")) == RUNS
    assert remote.fs.find(f"{remote.root}/tmp") == []

    store_b = tmp_path / "store_b"
    proc = renv.gloss("pull", "dag.yaml", "--remote", remote_url, store=store_b, check=True)
    assert (f"dag.yaml: pulled {RUNS} runs; 0 runs already in the store; 0 runs not on the "
            "remote") in proc.stdout
    assert f"pulled {RUNS} runs ({BLOBS} blobs, {BYTES} bytes) from {remote_url}" in proc.stdout
    summary = _run_here(renv, Store(store_b))
    assert (summary.ran, summary.restored, summary.from_remote) == (0, RUNS, 0)  # all local now
    assert Store(store_b).verify() == []
    assert (store_b / "views" / "r" / "a" / "counted" / "out.txt").read_text() == "ALPHAALPHA"

    # Read-through: a fresh store restores everything from the remote named by $GLOSS_REMOTE.
    store_c = tmp_path / "store_c"
    proc = renv.gloss("run", "dag.yaml", "--executor", "inline", "--display", "plain",
                      store=store_c, env={"GLOSS_REMOTE": remote_url}, check=True)
    assert f"ran=0 restored={RUNS} failed=0 from_remote={RUNS}" in proc.stdout
    assert "restored counted@a from remote" in proc.stderr
    assert Store(store_c).verify() == []
    assert sorted(_executions(renv)) == ["a", "b"]  # nothing executed after the first run


def test_a_file_url_names_a_folder_remote(renv, tmp_path):
    _push_all(renv, f"file://{tmp_path / 'remote'}")
    summary = _run_here(renv, Store(tmp_path / "fresh"), Remote(str(tmp_path / "remote")))
    assert (summary.ran, summary.restored, summary.from_remote) == (0, RUNS, RUNS)


# --- (b): a damaged store restores from the remote instead of re-running ---------------------
@pytest.mark.parametrize("damage", ["deleted", "corrupted", "repaired"])
def test_damaged_outputs_are_restored_from_the_remote_not_recomputed(renv, remote_url, damage):
    _push_all(renv, remote_url)
    store = renv.store
    runner = _runner(renv, store)
    runner.status()
    nodes = {n.id: n for n in runner.plan.nodes}
    part = store.output_path(nodes["double@a"].outputs["parts"]) / "part1.txt"
    out = store.output_path(nodes["counted@a"].outputs["out"])
    for path in (part, out):  # a file of a folder output and a file output
        blob = store.blob_path(digest_bytes(path.read_bytes()))
        blob.chmod(0o644)
        if damage == "deleted":
            path.unlink()
            blob.unlink()
        else:
            time.sleep(0.01)
            blob.write_bytes(b"tampered")  # the output file is a hard link to its blob
    if damage == "repaired":
        assert len(store.verify(repair=True)) == 2  # removes the files and the two manifests
        assert store.read_manifest(nodes["counted@a"].key) is None

    summary = _run_here(renv, store, Remote(remote_url))
    states = {n.id: (n.state, n.from_remote) for n in summary.nodes}
    assert states["double@a"] == states["counted@a"] == ("restored", True)
    assert (summary.ran, summary.restored, summary.from_remote) == (0, RUNS, 2)
    assert sorted(_executions(renv)) == ["a", "b"]  # counted@a did not execute again
    assert part.read_text() == "1:alpha" and out.read_text() == "ALPHAALPHA"
    assert store.verify() == []


def test_without_the_remote_a_damaged_run_is_recomputed(renv):
    summary = _run_here(renv, renv.store)
    (node,) = [n for n in summary.nodes if n.id == "counted@a"]
    renv.store.output_path(node.outputs["out"]).unlink()
    summary = _run_here(renv, renv.store)
    assert renv.ran(summary) == {"counted@a"}
    assert sorted(_executions(renv)) == ["a", "a", "b"]


# --- (d): interrupted transfers --------------------------------------------------------------
def test_an_interrupted_push_leaves_no_partial_blob_and_the_next_push_completes(
        renv, remote_url, tmp_path, monkeypatch):
    summary = _run_here(renv, renv.store)
    keys = [n.key for n in summary.nodes]
    remote = Remote(remote_url)
    put_file, calls = remote.fs.put_file, []

    def put_half_then_fail(local: str, key: str, **kw) -> None:
        """The fourth upload sends half of its bytes, then the connection drops."""
        calls.append(key)
        if len(calls) != 4:
            return put_file(local, key, **kw)
        half = tmp_path / "half"
        data = Path(local).read_bytes()
        half.write_bytes(data[: len(data) // 2])
        put_file(str(half), key, **kw)
        raise ConnectionResetError("connection reset by peer (simulated)")

    monkeypatch.setattr(remote.fs, "put_file", put_half_then_fail)
    with pytest.raises(RemoteError, match=r"push failed .*push again for the rest"):
        remote.push(renv.store, keys)
    blobs = _remote_files(remote, "blobs")
    assert 0 < len(blobs) < BLOBS
    assert all(digest_bytes(b) == d for d, b in blobs.items())  # no partial blob visible
    assert remote.fs.find(f"{remote.root}/tmp") == []  # the partial upload was removed
    for text in _remote_files(remote, "runs").values():  # a manifest only with all its blobs
        manifest = json.loads(text)
        assert all(f[1] in blobs for r in manifest["outputs"].values() for f in r["files"])

    report = Remote(remote_url).push(renv.store, keys)
    assert report.blobs == BLOBS - len(blobs) and report.runs + report.present == RUNS
    summary = _run_here(renv, Store(tmp_path / "fresh"), Remote(remote_url))
    assert (summary.ran, summary.from_remote) == (0, RUNS)


@pytest.mark.parametrize("failure", ["truncated", "reset"])
def test_an_interrupted_download_is_discarded_and_the_next_pull_completes(
        renv, remote_url, tmp_path, monkeypatch, failure):
    _push_all(renv, remote_url)
    store = Store(tmp_path / "fresh")
    remote = Remote(remote_url)
    get_file = remote.fs.get_file

    def get_half(key: str, local: str, **kw) -> None:
        """The first download stops half-way: silently (truncated) or with an error."""
        get_file(key, local, **kw)
        data = Path(local).read_bytes()
        Path(local).write_bytes(data[: len(data) // 2])
        monkeypatch.setattr(remote.fs, "get_file", get_file)
        if failure == "reset":
            raise ConnectionResetError("connection reset by peer (simulated)")

    monkeypatch.setattr(remote.fs, "get_file", get_half)
    missing = _runner(renv, store, remote).pull()
    assert missing  # the run of the bad blob, and what needs it, are not restored
    (problem,) = remote.pulled.problems
    if failure == "truncated":
        assert "failed verification" in problem and "discarded" in problem
        assert len(missing) == 3  # source, double and counted of one mesh
    else:
        assert "ConnectionResetError" in problem and remote.broken
        assert len(missing) == RUNS  # nothing more is asked of a remote that failed
    assert store.verify() == []  # nothing half-downloaded was published
    assert [p.name for p in (store.root / "tmp").iterdir()] == []

    again = Remote(remote_url)
    assert _runner(renv, store, again).pull() == []
    assert again.pulled.runs == len(missing) and again.pulled.problems == []
    summary = _run_here(renv, store)
    assert (summary.ran, summary.restored) == (0, RUNS)
    assert sorted(_executions(renv)) == ["a", "b"]


# --- (e): bad remotes ------------------------------------------------------------------------
def _one_error_line(proc, *fragments: str) -> None:
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("gloss: error: remote"), proc.stderr
    for fragment in fragments:
        assert fragment in lines[0]


def test_an_unknown_protocol_is_one_clear_error(renv):
    proc = renv.gloss("run", "dag.yaml", "--remote", "nosuch://bucket/x")
    _one_error_line(proc, "'nosuch://bucket/x'", "not a URL fsspec can open", "s3://bucket")


def test_a_remote_that_is_a_file_is_one_clear_error(renv):
    (renv.root / "afile").write_text("x")
    proc = renv.gloss("push", "dag.yaml", "--remote", str(renv.root / "afile"))
    _one_error_line(proc, "is a file, not a folder")


def test_push_without_a_remote_says_how_to_name_one(renv, monkeypatch):
    monkeypatch.delenv("GLOSS_REMOTE", raising=False)
    proc = renv.gloss("pull", "dag.yaml")
    assert proc.returncode == 2
    assert "needs a remote: give --remote URL" in proc.stderr and "GLOSS_REMOTE" in proc.stderr


def test_an_unreachable_s3_endpoint_is_one_clear_error(renv, tmp_path, monkeypatch):
    pytest.importorskip("s3fs", reason="s3fs is not installed (pip install -e .)")
    with socket.socket() as sock:  # a loopback port nothing listens on
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    _s3_settings(monkeypatch, tmp_path, f"http://127.0.0.1:{port}")
    start = time.monotonic()
    proc = renv.gloss("run", "dag.yaml", "--remote", "s3://bucket/cache")
    _one_error_line(proc, "'s3://bucket/cache' cannot be reached", "AWS_ENDPOINT_URL")
    assert "Traceback" not in proc.stderr
    assert time.monotonic() - start < 9


def test_an_empty_remote_warns_and_the_run_computes(renv, tmp_path):
    proc = renv.gloss("run", "dag.yaml", "--executor", "inline", "--remote",
                      str(tmp_path / "empty"), check=True)
    assert "holds no runs yet" in proc.stderr
    assert f"ran={RUNS} restored=0" in proc.stdout


def test_folder_remote_keeps_the_store_layout(renv, tmp_path):
    _push_all(renv, str(tmp_path / "remote"))
    root = tmp_path / "remote"
    for blob in (root / "blobs").glob("*/*"):
        assert blob.parent.name == blob.name[:2]
    for manifest in (root / "runs").glob("*/*.json"):
        assert manifest.parent.name == manifest.stem[:2]
        assert renv.store.manifest_path(manifest.stem).exists()
    shutil.rmtree(root / "blobs")
    summary = _run_here(renv, Store(tmp_path / "fresh"), Remote(str(root)))
    assert (summary.ran, summary.from_remote) == (RUNS, 0)  # manifests without blobs: computed


# --- transfers at once ------------------------------------------------------------------------
BURST = DAG.replace("  counted: {params: {record: executions.txt}}\n",
                    "  burst: {params: {files: 12, kib: 1, min_s: 0, max_s: 0}}\n")


@pytest.mark.parametrize("transfers", [1, 4])
def test_a_runs_blobs_move_transfers_at_a_time(renv, tmp_path, monkeypatch, transfers):
    renv.write(BURST)
    summary = _run_here(renv, renv.store)
    keys = [n.key for n in summary.nodes]
    url = str(tmp_path / "remote")
    remote = Remote(url, transfers)
    lock, flight, most = threading.Lock(), [0], [0]

    def slowly(transfer):
        """The transfer, counted while it is in flight and made to last 20 ms."""
        def wrapped(*args, **kw):
            with lock:
                flight[0] += 1
                most[0] = max(most[0], flight[0])
            try:
                time.sleep(0.02)
                return transfer(*args, **kw)
            finally:
                with lock:
                    flight[0] -= 1
        return wrapped

    monkeypatch.setattr(remote.fs, "put_file", slowly(remote.fs.put_file))
    pushed = remote.push(renv.store, keys)
    # 2 sources, 2 doubles (data + 2 parts) and 2 bursts (12 pieces, index, text): 36 blobs
    assert (pushed.runs, pushed.blobs) == (6, 36)
    assert most[0] == transfers  # a burst run's 14 blobs go up `transfers` at a time
    fresh, back = Store(tmp_path / "fresh"), Remote(url, transfers)
    most[0] = 0
    monkeypatch.setattr(back.fs, "get_file", slowly(back.fs.get_file))
    assert _runner(renv, fresh, back).pull() == []
    assert most[0] == transfers and back.pulled.blobs == 36 and back.pulled.problems == []
    assert fresh.verify() == []
    assert (_run_here(renv, fresh).ran, _run_here(renv, fresh).restored) == (0, 6)


def test_transfers_below_one_is_refused(tmp_path):
    with pytest.raises(ValueError, match="transfers must be at least 1, got 0"):
        Remote(str(tmp_path / "remote"), 0)
