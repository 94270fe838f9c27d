"""status, explain, lineage, gc and pins report what the tests changed (test 9)."""

from __future__ import annotations

import json

from pipeline.dag import load_dag
from pipeline.runner import Runner


def test_status_reports_pending_with_reasons_and_exit_code(env):
    proc = env.gloss("status", "dag.yaml")
    assert proc.returncode == 1
    assert "will run source@a: never run in this DAG" in proc.stdout
    assert "will run double@a: upstream source will run" in proc.stdout
    env.run()
    proc = env.gloss("status", "dag.yaml")
    assert proc.returncode == 0, proc.stdout
    assert "pending=0 cached=8" in proc.stdout
    env.write(env.dag_path.read_text().replace("double: {}", "double: {params: {factor: 3}}"))
    proc = env.gloss("status", "dag.yaml", "--json")
    assert proc.returncode == 1
    rows = {(r["stage"], r["mesh"]): r for r in json.loads(proc.stdout)}
    assert rows[("double", "a")]["reasons"] == ["params.factor: 2 -> 3"]
    assert rows[("source", "a")]["state"] == "cached"
    assert rows[("length", "a")]["reasons"] == ["upstream double will run"]


def test_explain_names_each_changed_field(env):
    env.run()
    text = env.dag_path.read_text().replace("double: {}", "double: {params: {factor: 3}}")
    env.write(text.replace("- {id: a, path: a.txt}", "- {id: a, path: a.txt, params: "
                           "{source: {suffix: '!'}}}"))
    proc = env.gloss("explain", "dag.yaml", "source", "--mesh", "a")
    assert "source@a will run:" in proc.stdout
    assert "params.suffix: \"\" -> \"!\"" in proc.stdout or "params.suffix:  -> !" in proc.stdout
    proc = env.gloss("explain", "dag.yaml", "double", "--mesh", "b")
    assert "params.factor: 2 -> 3" in proc.stdout
    (env.root / "b.txt").write_text("beta2")
    runner = Runner(load_dag(env.dag_path), env.store)
    lines = runner.explain("source", "b")
    assert lines == ["source@b will run:", "  input src changed"]
    proc = env.gloss("explain", "dag.yaml", "tail", "--mesh", "a")
    assert "upstream" in proc.stdout


def test_explain_suggests_the_instance_or_mesh_meant(env):
    proc = env.gloss("explain", "dag.yaml", "dubble", "--mesh", "a")
    assert proc.returncode == 2
    assert proc.stderr.strip() == ("gloss: error: no stage instance 'dubble' in dag.yaml; did "
                                   "you mean 'double'? instances: source, double, length, tail")
    proc = env.gloss("explain", "dag.yaml", "double", "--mesh", "c")
    assert proc.returncode == 2
    assert proc.stderr.strip() == ("gloss: error: double does not run for mesh 'c'; its "
                                   "meshes: a, b")
    proc = env.gloss("explain", "dag.yaml", "double")
    assert "give --mesh ID (one of a, b)" in proc.stderr


def test_explain_reports_code_change_by_file(env, tmp_path):
    from pipeline.explain import diff_fields

    old = {"code": "1", "params": {}, "inputs": {}}
    new = {"code": "2", "params": {}, "inputs": {}}
    changes = diff_fields(old, new, {"stages/x.py": "a", "stages/y.py": "b"},
                          {"stages/x.py": "c", "stages/y.py": "b", "stages/z.py": "d"})
    assert changes == ["code: stages/x.py changed, stages/z.py added"]


def test_lineage_walks_back_to_the_mesh_file(env):
    env.run()
    view = env.store.root / "views" / "t" / "a" / "tail" / "out.txt"
    proc = env.gloss("lineage", str(view))
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    for stage in ("tail@a", "length@a", "double@a", "source@a"):
        assert stage in out
    assert "mesh source" in out and "a.txt" in out
    assert out.index("tail@a") < out.index("length@a") < out.index("source@a")
    # a copy of an output anywhere on disk is found by content
    copy = env.root / "copy.txt"
    copy.write_bytes(view.read_bytes())
    assert "tail@a" in env.gloss("lineage", str(copy)).stdout


def test_lineage_shows_a_run_reached_twice_once(env):
    env.write(env.dag_path.read_text().replace("tail: {}", "tail: {inputs: {extra: double.data}}"))
    env.run()
    out = env.gloss("lineage", str(env.store.root / "views/t/a/tail/out.txt"), check=True).stdout
    lines = [line.strip() for line in out.splitlines()]
    double = [line for line in lines if line.startswith("run") and "double@a" in line]
    assert len(double) == 2 and double[1].endswith("double@a (shown above)")
    assert sum("source@a (stage source" in line for line in lines) == 1


def test_gc_keeps_latest_and_pinned_and_removes_the_rest(env):
    env.run()
    old = {n.id: n for n in env.run().nodes}
    env.write(env.dag_path.read_text().replace("double: {}", "double: {params: {factor: 3}}"))
    env.run()
    before = set(env.store.all_manifest_keys())
    assert len(before) == 12  # 8, then double and length again for both meshes
    proc = env.gloss("gc", "--dry-run")
    assert "would delete 4 runs" in proc.stdout
    assert set(env.store.all_manifest_keys()) == before
    # pin one of the superseded runs by its view-independent digest
    pinned = old["double@a"]
    assert env.gloss("pin", pinned.outputs["data"]["digest"]).returncode == 0
    proc = env.gloss("gc")
    assert "deleted 3 runs" in proc.stdout
    after = set(env.store.all_manifest_keys())
    assert old["double@b"].key not in after and pinned.key in after
    assert env.store.output_path(pinned.outputs["data"]).read_text() == "alphaalpha"
    assert env.run().ran == 0  # nothing the latest runs need was removed
    assert env.store.verify() == []
    assert env.gloss("unpin", pinned.key).returncode == 0
    assert "deleted 1 runs" in env.gloss("gc").stdout


def test_single_runs_outside_a_dag_are_pinned(env):
    runner = Runner(load_dag(env.dag_path), env.store, __import__(
        "pipeline.executors", fromlist=["InlineExecutor"]).InlineExecutor(),
        targets=["double"], meshes=["a"], pinned=True)
    summary = runner.run()
    assert summary.ran == 2
    pins = env.store.pins()
    assert len(pins) == 2 and all("outside a DAG" in v for v in pins.values())
    assert "double@a" in env.gloss("pins").stdout


def test_targets_may_come_before_or_after_the_options(env):
    before = env.gloss("status", "dag.yaml", "double", "--mesh", "a", "--json")
    after = env.gloss("status", "dag.yaml", "--mesh", "a", "--json", "double")
    split = env.gloss("status", "dag.yaml", "source", "--mesh", "a", "double")
    assert before.returncode == after.returncode == split.returncode == 1
    rows = json.loads(after.stdout)
    assert rows == json.loads(before.stdout)
    assert {(r["stage"], r["mesh"]) for r in rows} == {("source", "a"), ("double", "a")}
    proc = env.gloss("run", "dag.yaml", "--mesh", "b", "-q", "double")
    assert proc.returncode == 0, proc.stderr
    ran = {(r["stage"], r["mesh"]) for r in json.loads(
        env.gloss("status", "dag.yaml", "--json").stdout) if r["state"] == "cached"}
    assert ran == {("source", "b"), ("double", "b")}
    # an option no command has is still an error, wherever it stands
    proc = env.gloss("status", "dag.yaml", "double", "--colour")
    assert proc.returncode == 2 and "unrecognized arguments: --colour" in proc.stderr
