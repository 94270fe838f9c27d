"""Crash safety, resumable scratch, concurrency, corruption, keep-going, secrets (tests 5-7, 9)."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import time
from pathlib import Path

from pipeline.store import Store

STEPS = """
name: s
stages_package: tests.engine.stages
meshes: [{id: a, path: a.txt}]
stages:
  source: {}
  steps: {params: {steps: 10}}
"""


def _manifests(store: Store, stage: str) -> list[dict]:
    return [m for k in store.all_manifest_keys() if (m := store.read_manifest(k))["stage"] == stage]


def test_killed_stage_leaves_no_manifest_and_next_run_recomputes(env):
    env.write(STEPS)
    proc = env.gloss("run", "dag.yaml", "--executor", "inline", env={"GLOSS_TEST_KILL_AT": "4"})
    assert proc.returncode != 0
    assert _manifests(env.store, "steps") == []
    assert len(_manifests(env.store, "source")) == 1  # what finished before the kill stays
    left = [p for p in (env.store.root / "tmp").iterdir() if p.is_dir()]
    assert len(left) == 1  # the killed attempt's work folder
    proc = env.gloss("run", "dag.yaml", "--executor", "inline", check=True)
    assert "ran=1 restored=1 failed=0" in proc.stdout
    assert len(_manifests(env.store, "steps")) == 1
    assert not left[0].exists()  # the next attempt of the same key removed it
    assert list((env.store.root / "tmp").iterdir()) == []


DIE_AFTER_MANIFEST = """
import os, sys
from pipeline import store
write = store.Store.write_manifest

def write_manifest(self, manifest):
    mtime = write(self, manifest)
    if manifest["stage"] == "steps":
        os._exit(9)  # dies as under SIGKILL, right after the manifest is in place
    return mtime

store.Store.write_manifest = write_manifest
from pipeline.cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_a_run_killed_right_after_its_manifest_leaves_nothing_in_tmp(env):
    # Such a run is restored from then on, never started again: a work folder it left in tmp/
    # would stay for good (seen while writing bench/killfuzz.py, whose kills rarely land there).
    env.write(STEPS)
    (env.root / "die.py").write_text(DIE_AFTER_MANIFEST)
    argv, full_env = env.command("run", "dag.yaml", "--executor", "inline")
    proc = subprocess.run([argv[0], str(env.root / "die.py"), *argv[3:]], env=full_env,
                          cwd=env.root, capture_output=True, text=True)
    assert proc.returncode == 9, proc.stderr
    assert len(_manifests(env.store, "steps")) == 1
    tmp = env.store.root / "tmp"
    assert list(tmp.iterdir()) == []
    assert "ran=0 restored=2 failed=0" in env.gloss("run", "dag.yaml", check=True).stdout
    assert list(tmp.iterdir()) == []


def test_gc_removes_an_old_work_folder_whose_killed_run_left_its_lock(env):
    env.write(STEPS)
    env.gloss("run", "dag.yaml", "--executor", "inline", env={"GLOSS_TEST_KILL_AT": "4"})
    (left,) = [p for p in (env.store.root / "tmp").iterdir() if p.is_dir()]
    assert (env.store.root / "locks" / f"{left.name.split('.')[0]}.lock").exists()
    env.write(STEPS.replace("steps: 10", "steps: 12"))  # the killed run's key never runs again
    env.gloss("run", "dag.yaml", "--executor", "inline", check=True)
    env.gloss("gc", check=True)
    assert left.exists()  # younger than an hour: kept
    old = time.time() - 7200
    os.utime(left, (old, old))
    env.gloss("gc", check=True)
    assert not left.exists()  # its lock's holder is dead: nobody can be using it


def test_killed_worker_in_pool_is_reported_with_log_and_nothing_published(env):
    env.write(STEPS)
    proc = env.gloss("run", "dag.yaml", "--executor", "local", "--jobs", "1",
                     env={"GLOSS_TEST_KILL_AT": "2"})
    assert proc.returncode == 1
    assert "FAILED stage 'steps' mesh 'a'" in proc.stderr
    assert "died" in proc.stderr and "log:" in proc.stderr
    assert "ran=1 restored=0 failed=1" in proc.stdout
    assert _manifests(env.store, "steps") == []


def test_killed_run_resumes_from_scratch_and_equals_uninterrupted(env, tmp_path):
    env.write(STEPS)
    env.gloss("run", "dag.yaml", "--executor", "inline", env={"GLOSS_TEST_KILL_AT": "6"})
    scratch = list((env.store.root / "scratch").iterdir())
    assert len(scratch) == 1
    assert json.loads((scratch[0] / "ckpt.json").read_text())["step"] == 6
    env.gloss("run", "dag.yaml", "--executor", "inline", check=True)
    (run,) = _manifests(env.store, "steps")
    log = (env.store.root / run["log"]).read_text()
    assert "starting at step 6" in log
    assert not (env.store.root / "scratch" / run["key"]).exists()  # removed once published
    resumed = env.store.output_path(run["outputs"]["result"]).read_text()
    fresh = Store(tmp_path / "fresh")
    env.gloss("run", "dag.yaml", "--executor", "inline", store=fresh.root, check=True)
    (run2,) = _manifests(fresh, "steps")
    assert run2["key"] == run["key"]
    assert run2["outputs"]["result"]["digest"] == run["outputs"]["result"]["digest"]
    assert fresh.output_path(run2["outputs"]["result"]).read_text() == resumed


def test_two_concurrent_runs_compute_each_key_once(env):
    env.write(STEPS.replace("steps: 10", "steps: 8"))
    argv, full_env = env.command("run", "dag.yaml", "--executor", "local", "--jobs", "1",
                                 env={"GLOSS_TEST_SLEEP": "0.1"})
    procs = [subprocess.Popen(argv, cwd=env.root, env=full_env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outs = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    lines = sorted(o[0].strip().splitlines()[-1] for o in outs)
    # Each key once: the two runs together computed 2 runs, the rest was restored.
    ran = sum(int(line.split()[0].split("=")[1]) for line in lines)
    assert ran == 2, lines
    assert len(env.store.all_manifest_keys()) == 2
    assert env.store.verify() == []


def test_flipped_byte_is_detected_and_recomputed(env):
    first = {n.id: n for n in env.run().nodes}
    record = first["double@a"].outputs["data"]
    blob = env.store.blob_path(record["digest"])
    blob.chmod(0o644)
    data = bytearray(blob.read_bytes())
    data[0] ^= 0xFF
    time.sleep(0.01)
    blob.write_bytes(bytes(data))
    (problem,) = env.store.verify()
    assert (problem.run, problem.what, problem.key) == ("double@a (t)", "corrupted",
                                                        first["double@a"].key)
    summary = env.run()
    assert env.ran(summary) == {"double@a"}
    assert env.store.output_path(record).read_text() == "alphaalpha"
    assert env.store.verify() == []


def _tree(root):
    """Every path under the store with its size and modification time."""
    return {p: (p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(root.rglob("*"))}


def test_status_and_explain_report_a_corrupted_output_and_change_nothing(env):
    first = {n.id: n for n in env.run().nodes}
    blob = env.store.blob_path(first["double@a"].outputs["data"]["digest"])
    blob.chmod(0o644)
    blob.write_bytes(b"tampered")
    before = _tree(env.store.root)
    proc = env.gloss("status", "dag.yaml")
    assert proc.returncode == 1
    assert "outputs missing or corrupted in the store" in proc.stdout
    env.gloss("explain", "dag.yaml", "double", "--mesh", "a", check=True)
    assert _tree(env.store.root) == before  # inspection reads only
    assert blob.read_bytes() == b"tampered"
    assert env.ran(env.run()) == {"double@a"}  # the run removes it and recomputes


def test_verify_cli_reports_and_repairs(env):
    env.run()
    (blob,) = [p for p in (env.store.root / "blobs").glob("*/*") if p.read_bytes() == b"alpha"]
    blob.chmod(0o644)
    blob.write_bytes(b"alphb")
    proc = env.gloss("verify")
    assert proc.returncode == 1
    assert re.search(r"^source@a \(t\): outputs/../\w+/\S+ corrupted$", proc.stdout, re.M)
    assert "verify: 1 problem(s) in 1 run(s)" in proc.stdout
    proc = env.gloss("verify", "--repair")
    assert proc.returncode == 1 and "the next run redoes: source@a (t)" in proc.stdout
    assert env.gloss("verify").returncode == 0
    assert env.ran(env.run()) == {"source@a"}


def test_verify_names_a_missing_output_file_by_run_and_path(env):
    first = {n.id: n for n in env.run().nodes}
    record = first["double@b"].outputs["data"]
    path = env.store.output_path(record)
    path.unlink()  # deleted by hand: no blob is corrupted, the output is gone
    (problem,) = env.store.verify()
    assert str(problem) == f"double@b (t): {path.relative_to(env.store.root)} missing"
    assert env.store.verify(repair=True) == [problem]
    assert env.store.verify() == []
    assert env.ran(env.run()) == {"double@b"}
    assert env.store.output_path(record).read_text() == "betabeta"
    # an output replaced by another file of the same size (no longer a link to its blob)
    path.chmod(0o644)
    path.unlink()
    path.write_text("betaBETA")
    (problem,) = env.store.verify()
    assert str(problem) == f"double@b (t): {path.relative_to(env.store.root)} corrupted"


def test_failure_reports_stage_mesh_and_log_and_keep_going(env):
    env.write("""
        name: f
        stages_package: tests.engine.stages
        meshes: [{id: a, path: a.txt}, {id: b, path: b.txt}]
        stages:
          source: {}
          fail: {params: {fail_for: [a]}}
    """)
    proc = env.gloss("run", "dag.yaml", "--executor", "inline", "--stop-on-failure")
    assert proc.returncode == 1
    assert "FAILED stage 'fail' mesh 'a': RuntimeError: asked to fail for a" in proc.stderr
    log = proc.stderr.split("log: ")[1].split()[0]
    assert "asked to fail for a" in Path(log).read_text()
    assert "not_run=" in proc.stdout
    proc = env.gloss("run", "dag.yaml", "--executor", "inline", "--keep-going")
    assert proc.returncode == 1
    assert "ran=1 restored=2 failed=1" in proc.stdout
    assert "ran fail@b" in proc.stderr and "mesh 'b'" not in proc.stderr
    ok = [m for m in _manifests(env.store, "fail")]
    assert [m["mesh"] for m in ok] == ["b"]


def test_secret_value_never_stored_or_logged(env, monkeypatch):
    env.write("""
        name: sec
        stages_package: tests.engine.stages
        meshes: [{id: a, path: a.txt}]
        stages:
          source: {}
          secretive: {}
    """)
    monkeypatch.setenv("GLOSS_TEST_KEY", "sk-very-secret-123")
    summary = env.run()
    assert summary.ok
    for path in env.store.root.rglob("*"):
        if path.is_file():
            assert b"sk-very-secret-123" not in path.read_bytes(), path
    (run,) = _manifests(env.store, "secretive")
    assert run["fields"]["params"] == {"api_key_env": "GLOSS_TEST_KEY"}
    assert "calling the service with key ***" in (env.store.root / run["log"]).read_text()
    monkeypatch.delenv("GLOSS_TEST_KEY")
    env.store.manifest_path(run["key"]).unlink()
    failed = env.run()
    (node,) = [n for n in failed.nodes if n.state == "failed"]
    assert "GLOSS_TEST_KEY" in node.error and "not set" in node.error


def _as_from_a_shell() -> None:
    """In the child before exec: Ctrl-C handled by default and not blocked, as a shell starts a
    command (a library in the test process may have left SIGINT ignored at the C level, which a
    child would inherit, and Python then never raises KeyboardInterrupt)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, [signal.SIGINT])


def test_an_interrupted_run_records_what_finished(env):
    # 40 steps of 0.5 s: the Ctrl-C lands mid-stage even when the machine is busy
    env.write(STEPS.replace("steps: 10", "steps: 40"))
    argv, full_env = env.command("run", "dag.yaml", "--executor", "inline")
    proc = subprocess.Popen(argv, env={**full_env, "GLOSS_TEST_SLEEP": "0.5"}, cwd=env.root,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_as_from_a_shell)
    deadline = time.monotonic() + 60
    while not (_manifests(env.store, "source") and list(env.store.root.glob("tmp/*.progress.*"))):
        assert time.monotonic() < deadline, "the run never reached the steps stage"
        time.sleep(0.1)
    assert _manifests(env.store, "steps") == []
    proc.send_signal(signal.SIGINT)  # Ctrl-C while `steps` runs
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "gloss: error: interrupted" in err, (out, err)
    nodes = env.store.read_dag_state("s")["nodes"]
    assert set(nodes) == {"source@a"}  # the finished run is recorded, the interrupted one not
    assert (env.store.root / "views/s/a/source").exists()
    status = env.gloss("status", "dag.yaml").stdout
    assert re.search(r"^source\s+cached=1 will-run=0$", status, re.M)
    assert "ran=1 restored=1 failed=0" in env.gloss("run", "dag.yaml", check=True).stdout
