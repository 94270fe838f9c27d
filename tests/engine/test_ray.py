"""The Ray executor on a real two-node Ray cluster on loopback (issue 8).

One cluster for the whole module: a head and one extra worker node, 1 CPU each, started with
`ray start --block` in their own process groups and stopped by terminating those processes.
Drivers are `gloss run --executor ray` subprocesses with RAY_ADDRESS set, as a user runs them.
"""

from __future__ import annotations

import json
import os
import re
import secrets
import signal
import socket
import subprocess
import sys
import time
from concurrent.futures import Future
from pathlib import Path

import pytest

from pipeline import locks
from pipeline.dag import load_dag
from pipeline.executors import LocalExecutor
from pipeline.locks import FileLock, LockTimeout
from pipeline.ray_executor import RayExecutor, run_on_node, store_id
from pipeline.runner import Runner
from pipeline.store import Store
from pipeline.worker import RunResult, RunSpec


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_node(args: list[str], log: Path, env: dict[str, str]) -> subprocess.Popen:
    """`ray start ... --block` in its own process group; returns once the node is up."""
    with log.open("w") as out:
        proc = subprocess.Popen([sys.executable, "-m", "ray.scripts.scripts", "start", *args,
                                 "--num-cpus=1", "--object-store-memory=80000000",
                                 "--node-ip-address=127.0.0.1", "--disable-usage-stats",
                                 "--block"], stdout=out, stderr=subprocess.STDOUT, env=env,
                                start_new_session=True)
    deadline = time.monotonic() + 120
    while "Ray runtime started" not in log.read_text():
        if proc.poll() is not None or time.monotonic() > deadline:
            _stop_node(proc)
            raise RuntimeError(f"ray start {' '.join(args)} failed:\n{log.read_text()}")
        time.sleep(0.2)
    return proc


def _stop_node(proc: subprocess.Popen) -> None:
    """Terminate a `ray start --block` process (it stops its node), its group if it hangs."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


@pytest.fixture(scope="module")
def cluster(tmp_path_factory) -> dict[str, str]:
    """A two-node cluster on loopback; the environment a driver needs to join it."""
    pytest.importorskip("ray", reason="the Ray executor is an extra: pip install "
                        "'gloss-pipeline[ray]'")
    root = tmp_path_factory.mktemp("ray")
    token = root / "token"
    token.write_text(secrets.token_hex(32))
    env = {**os.environ, "RAY_AUTH_TOKEN_PATH": str(token), "RAY_USAGE_STATS_ENABLED": "0"}
    env.pop("RAY_ADDRESS", None)
    port = _free_port()
    address = f"127.0.0.1:{port}"
    nodes = [_start_node(["--head", f"--port={port}", "--include-dashboard=false",
                          f"--dashboard-port={_free_port()}",
                          f"--ray-client-server-port={_free_port()}", f"--temp-dir={root}/t"],
                         root / "head.log", env)]
    try:
        nodes.append(_start_node([f"--address={address}"], root / "worker.log", env))
        yield {"RAY_ADDRESS": address, "RAY_AUTH_TOKEN_PATH": str(token),
               "RAY_USAGE_STATS_ENABLED": "0"}
    finally:
        for proc in reversed(nodes):
            _stop_node(proc)


def _meshes(env, n: int) -> None:
    (env.root / "meshes").mkdir(exist_ok=True)
    for i in range(n):
        (env.root / "meshes" / f"m{i}.txt").write_text(f"mesh number {i} " * (i + 1))


def _runs(store: Store) -> list[dict]:
    return [store.read_manifest(k) for k in store.all_manifest_keys()]


def _digests(store: Store) -> dict[tuple[str, str, str], str]:
    """(instance, mesh, output) -> digest of every run in the store."""
    return {(m["instance"], m["mesh"], name): record["digest"]
            for m in _runs(store) for name, record in m["outputs"].items()}


def _where(store: Store, run: dict) -> dict[str, str]:
    """node, pid and actor of a run, from the line the test stages log."""
    line = re.search(r"ran on (node=\S+ pid=\S+ actor=\S+)", (store.root / run["log"]).read_text())
    return dict(kv.split("=") for kv in line.group(1).split())


BATCH = """
name: batch
stages_package: tests.engine.stages
keep_going: true
meshes: [{glob: "meshes/*.txt"}]
stages:
  source: {}
  node: {}
  warmnode: {}
"""


@pytest.mark.slow
def test_batch_runs_on_both_nodes_with_the_local_executors_digests(env, cluster):
    _meshes(env, 6)
    env.write(BATCH)
    proc = env.gloss("run", "dag.yaml", "--executor", "ray", "--display", "plain",
                     env=cluster)
    assert proc.returncode == 0, proc.stderr
    assert "ran=18 restored=0 failed=0" in proc.stdout
    # warmnode declares a GPU; the cluster has none: one warning, and the runs still happen.
    assert proc.stderr.count("declares 1 GPU(s) but the Ray cluster has no GPUs") == 1

    runs = _runs(env.store)
    where = {(r["instance"], r["mesh"]): _where(env.store, r) for r in runs
             if r["instance"] in ("node", "warmnode")}
    assert len({w["node"] for w in where.values()}) == 2  # both Ray nodes did work
    assert len({w["pid"] for w in where.values()}) >= 2
    warm = [w for (instance, _), w in where.items() if instance == "warmnode"]
    assert len(warm) == 6 and all(w["actor"] != "None" for w in warm)
    # One pool of at most 2 actors (2 CPUs): the model was loaded once per actor, not per mesh.
    loads = sum("loading test-model-v1" in (env.store.root / r["log"]).read_text()
                for r in runs if r["instance"] == "warmnode")
    assert 1 <= loads <= len({w["actor"] for w in warm}) <= 2

    local = Store(env.root / "local")
    summary = Runner(load_dag(env.dag_path), local, LocalExecutor(2)).run()
    assert summary.ran == 18 and summary.failed == 0
    assert _digests(local) == _digests(env.store)
    assert len(_digests(local)) == 18
    assert env.store.verify() == []


KILL = """
name: kill
stages_package: tests.engine.stages
meshes: [{glob: "meshes/*.txt"}]
stages:
  source: {}
  killonce: {params: {marker_dir: MARKERS}}
  killonce_warm: {params: {marker_dir: MARKERS}}
"""


@pytest.mark.slow
def test_killed_worker_is_retried_and_only_the_retry_is_published(env, cluster):
    _meshes(env, 2)
    markers = env.root / "markers"
    markers.mkdir()
    env.write(KILL.replace("MARKERS", str(markers)))
    proc = env.gloss("run", "dag.yaml", "--executor", "ray", "--display", "plain",
                     env=cluster)
    assert proc.returncode == 0, proc.stderr
    assert "ran=6 restored=0 failed=0" in proc.stdout
    # Every (stage, mesh) was killed once: a plain task and an actor, both retried.
    assert sorted(p.name for p in markers.iterdir()) == [
        "killonce-m0", "killonce-m1", "killonce_warm-m0", "killonce_warm-m1"]

    runs = [r for r in _runs(env.store) if r["stage"].startswith("killonce")]
    assert len(runs) == 4  # one manifest per run: the killed attempts left none
    published = [p.read_text() for p in (env.store.root / "blobs").rglob("*") if p.is_file()]
    for run in runs:
        text = (env.root / "meshes" / f"{run['mesh']}.txt").read_text()
        half = len(text) // 2
        out = env.store.output_path(run["outputs"]["out"]).read_text()
        assert out == text[:half] + text[half:].upper()
        killed_pid = (markers / f"{run['stage']}-{run['mesh']}").read_text()
        log = (env.store.root / run["log"]).read_text()
        retry = re.search(r"retried attempt in pid (\d+) \(first was pid (\d+)\)", log)
        assert retry and retry.group(2) == killed_pid and retry.group(1) != killed_pid
        assert text[:half] not in published  # the killed attempt's half file never was
    assert env.store.verify() == []


TWO_DRIVERS = """
name: shared
stages_package: tests.engine.stages
meshes: [{glob: "meshes/*.txt"}]
stages:
  source: {}
  sleepy: {params: {seconds: 0.4}}
"""


@pytest.mark.slow
def test_two_drivers_on_one_store_compute_each_key_once(env, cluster):
    _meshes(env, 4)
    env.write(TWO_DRIVERS)
    argv, full_env = env.command("run", "dag.yaml", "--executor", "ray", "-q", env=cluster)
    procs = [subprocess.Popen(argv, cwd=env.root, env=full_env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outs = [p.communicate(timeout=180) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    ran = [int(re.search(r"ran=(\d+)", out).group(1)) for out, _ in outs]
    restored = [int(re.search(r"restored=(\d+)", out).group(1)) for out, _ in outs]
    assert sum(ran) == 8, outs  # 4 meshes x 2 stages, each computed by one driver only
    assert [r + s for r, s in zip(ran, restored, strict=True)] == [8, 8]
    assert len(env.store.all_manifest_keys()) == 8
    assert env.gloss("verify").returncode == 0


FAILING = """
name: failing
stages_package: tests.engine.stages
keep_going: true
meshes: [{glob: "meshes/*.txt"}]
stages:
  source: {}
  fail: {params: {fail_for: [m1]}}
"""


@pytest.mark.slow
def test_failed_mesh_does_not_stop_the_batch_and_is_listed_with_its_log(env, cluster):
    _meshes(env, 3)
    env.write(FAILING)
    proc = env.gloss("run", "dag.yaml", "--executor", "ray", "--display", "plain",
                     env=cluster)
    assert proc.returncode == 1
    assert "ran=5 restored=0 failed=1" in proc.stdout
    assert "FAILED stage 'fail' mesh 'm1': RuntimeError: asked to fail for m1" in proc.stderr
    log = Path(proc.stderr.split("log: ")[1].split()[0])
    assert "asked to fail for m1" in log.read_text() and "Traceback" in log.read_text()
    assert sorted(m["mesh"] for m in _runs(env.store) if m["stage"] == "fail") == ["m0", "m2"]


# --- without a cluster ---------------------------------------------------------------------

def _spec(store_root: Path) -> RunSpec:
    return RunSpec(key="k" * 64, store_root=str(store_root), module="tests.engine.stages.node",
                   stage_name="node", instance="node", dag="d", mesh=None, meshes=[], params={},
                   inputs={}, manifest_inputs={}, fields={}, code_modules={}, seed=0)


def test_worker_refuses_a_store_that_is_not_the_drivers(tmp_path):
    driver = store_id(str(tmp_path / "store"))
    assert store_id(str(tmp_path / "store")) == driver  # made once, then read back
    missing = run_on_node(_spec(tmp_path / "elsewhere"), driver)
    assert missing.outputs is None
    assert missing.error.startswith(f"the store {tmp_path / 'elsewhere'} does not exist on "
                                    "Ray node ")
    assert "every node mounts at the same path (--store or GLOSS_STORE)" in missing.error
    store_id(str(tmp_path / "lookalike"))  # a node-local folder at the store's path
    other = run_on_node(_spec(tmp_path / "lookalike"), driver)
    assert "is a different folder than the driver's" in other.error


def test_missing_ray_gives_the_install_hint(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(ImportError, match=re.escape("pip install 'gloss-pipeline[ray]'")):
        RayExecutor()


class FakeRay:
    """Just enough of the `ray` module to drive RayExecutor's placement without a cluster:
    every task and actor call is recorded with its options and finished by the test."""

    class exceptions:
        class RayError(Exception):
            pass

        class RayTaskError(RayError):
            cause = None

    def __init__(self, cpus: int, gpus: int = 0):
        self.resources = {"CPU": cpus, "GPU": gpus}
        self.calls: list[tuple[int | str, dict, FakeRef]] = []  # (actor or "task", options, ref)
        self.actors: list[dict] = []  # options of each created actor
        self.killed: list[int] = []

    def init(self, **kwargs) -> None:
        self.init_kwargs = kwargs

    def shutdown(self) -> None:
        pass

    def cluster_resources(self) -> dict:
        return self.resources

    def nodes(self) -> list[dict]:
        return [{"Alive": True, "Resources": self.resources}]

    def kill(self, handle) -> None:
        self.killed.append(handle.index)

    def remote(self, target):
        return FakeRemote(self, target, {})


class FakeRef:
    def __init__(self):
        self._future: Future = Future()

    def future(self) -> Future:
        return self._future


class FakeRemote:
    def __init__(self, fake: FakeRay, target, options: dict):
        self.fake, self.target, self.opts = fake, target, options

    def options(self, **options) -> FakeRemote:
        return FakeRemote(self.fake, self.target, options)

    def remote(self, *args):
        if isinstance(self.target, type):  # an actor: its handle
            self.fake.actors.append(self.opts)
            return FakeHandle(self.fake, len(self.fake.actors) - 1)
        ref = FakeRef()
        self.fake.calls.append(("task", self.opts, ref))
        return ref


class FakeHandle:
    def __init__(self, fake: FakeRay, index: int):
        self.fake, self.index = fake, index
        self.run = self

    def remote(self, *args) -> FakeRef:
        ref = FakeRef()
        self.fake.calls.append((self.index, self.fake.actors[self.index], ref))
        return ref


def _fake_executor(monkeypatch, cpus: int, gpus: int = 0, **kw):
    fake = FakeRay(cpus, gpus)
    monkeypatch.setitem(sys.modules, "ray", fake)
    return fake, RayExecutor(address="fake:1", **kw)


def _run(tmp_path: Path, stage: str, cpus: int = 1, gpus: int = 0, warm: bool = False):
    spec = _spec(tmp_path / "store")
    spec.module, spec.stage_name, spec.cpus, spec.gpus, spec.warm = (
        f"tests.engine.stages.{stage}", stage, cpus, gpus, warm)
    return spec


def _finish(fake: FakeRay, i: int) -> None:
    fake.calls[i][2].future().set_result(RunResult("k", {}, computed=True))


def test_warm_runs_share_a_pool_sized_by_the_cluster(monkeypatch, tmp_path):
    fake, ex = _fake_executor(monkeypatch, cpus=2)
    assert ex.slots == 2
    first = ex.submit(_run(tmp_path, "warmnode", warm=True))
    ex.submit(_run(tmp_path, "warmnode", warm=True))  # the first is busy: a second actor
    ex.submit(_run(tmp_path, "warmnode", warm=True))  # pool full (2 CPUs): queued on actor 0
    assert [c[0] for c in fake.calls] == [0, 1, 0]
    assert fake.actors == [{"num_cpus": 1, "num_gpus": 0, "max_restarts": -1,
                            "max_task_retries": 2}] * 2
    _finish(fake, 0)
    assert first.result().computed
    _finish(fake, 1)
    ex.submit(_run(tmp_path, "warmnode", warm=True))  # actor 1 is idle: reused, model loaded
    assert fake.calls[3][0] == 1 and len(fake.actors) == 2 and fake.killed == []
    ex.shutdown()
    assert fake.killed == [0, 1]


def test_plain_runs_use_idle_actors_and_release_them_when_they_need_the_gpu(monkeypatch,
                                                                            tmp_path):
    fake, ex = _fake_executor(monkeypatch, cpus=2, gpus=1)
    ex.submit(_run(tmp_path, "warmnode", gpus=1, warm=True))
    assert fake.actors[0]["num_gpus"] == 1
    _finish(fake, 0)
    ex.submit(_run(tmp_path, "node"))  # a CPU run fits the idle actor: no new worker, no kill
    assert fake.calls[1][0] == 0 and fake.killed == []
    _finish(fake, 1)
    ex.submit(_run(tmp_path, "node", gpus=1))  # the only GPU is held by the idle actor
    assert fake.calls[2][:2] == ("task", {"num_cpus": 1, "num_gpus": 1, "max_retries": 2})
    assert fake.killed == [0]
    ex.shutdown()


def test_gpu_runs_on_a_cluster_without_gpus_ask_for_none(monkeypatch, tmp_path, caplog):
    fake, ex = _fake_executor(monkeypatch, cpus=2)
    for _ in range(2):
        ex.submit(_run(tmp_path, "node", cpus=4, gpus=1))
    assert [c[1] for c in fake.calls] == [{"num_cpus": 2, "num_gpus": 0, "max_retries": 2}] * 2
    warnings = [r.getMessage() for r in caplog.records if r.name == "gloss.ray"]
    assert warnings == [
        "stage 'node' declares 4 CPU(s) but the Ray cluster has at most 2 CPUs per node: its "
        "runs get 2 (results are the same; only speed differs)",
        "stage 'node' declares 1 GPU(s) but the Ray cluster has no GPUs: its runs get 0 "
        "(results are the same; only speed differs)"]
    ex.shutdown()


def test_idle_actors_are_released_after_warm_idle_s(monkeypatch, tmp_path):
    fake, ex = _fake_executor(monkeypatch, cpus=2, warm_idle_s=0.0)
    ex.submit(_run(tmp_path, "warmnode", warm=True))
    _finish(fake, 0)
    deadline = time.monotonic() + 10
    while not fake.killed and time.monotonic() < deadline:
        time.sleep(0.05)
    assert fake.killed == [0]
    ex.shutdown()


def test_a_worker_lost_on_every_attempt_is_a_failed_run_with_its_log(monkeypatch, tmp_path):
    fake, ex = _fake_executor(monkeypatch, cpus=1)
    lost = ex.submit(_run(tmp_path, "node"))
    fake.calls[0][2].future().set_exception(fake.exceptions.RayError("worker crashed"))
    result = lost.result()
    assert result.outputs is None
    assert result.error == ("the Ray worker running it died on 3 attempts (killed, out of "
                            "memory, or its node was lost): RayError")
    assert result.log == str(Store(tmp_path / "store").log_path("k" * 64))
    # An exception of the engine itself reaches the driver as what was raised.
    raised = ex.submit(_run(tmp_path, "node"))
    error = fake.exceptions.RayTaskError("node")
    error.cause = ModuleNotFoundError("No module named 'stages.nodes'")
    fake.calls[1][2].future().set_exception(error)
    assert raised.exception() is error.cause
    ex.shutdown()


def test_lock_from_another_pid_namespace_with_our_host_name_waits_for_its_heartbeat(tmp_path):
    """Ray nodes in containers can share a host name but not pids: a pid that is dead here may
    be a live holder there, so only the heartbeat can make such a lock stale."""
    path = tmp_path / "k.lock"
    exited = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                            capture_output=True, text=True, check=True)
    owner = {"host": locks.HOST, "pidns": "another-boot/pid:[1]", "pid": int(exited.stdout),
             "start": "", "token": "x"}
    path.write_text(json.dumps(owner))
    with pytest.raises(LockTimeout):
        FileLock(path, timeout=0.3).acquire()  # fresh heartbeat: respected
    old = time.time() - 2 * locks.STALE_AFTER
    os.utime(path, (old, old))
    with FileLock(path, timeout=1):  # heartbeat gone: broken
        pass
    path.write_text(json.dumps({**owner, "pidns": locks.PID_NAMESPACE}))
    with FileLock(path, timeout=1):  # the same dead pid in our namespace: broken at once
        pass
