"""Cache hits and misses: what re-runs after each kind of change (tests 1-4 of the issue)."""

from __future__ import annotations

import json
import os
import sys
import textwrap

from pipeline.dag import load_dag
from pipeline.executors import InlineExecutor, LocalExecutor
from pipeline.runner import Runner
from tests.engine.conftest import BASIC

ALL = {f"{s}@{m}" for s in ("source", "double", "length", "tail") for m in ("a", "b")}


def test_first_run_computes_everything_second_run_nothing(env):
    first = env.run()
    assert env.ran(first) == ALL
    assert (first.ran, first.restored, first.failed) == (8, 0, 0)
    second = env.run()
    assert env.ran(second) == set()
    assert (second.ran, second.restored) == (0, 8)
    manifests = list((env.store.root / "runs").glob("*/*.json"))
    assert len(manifests) == 8


def test_a_no_op_rerun_starts_no_worker_process(env):
    first = LocalExecutor(2)
    try:
        assert env.runner_with(first).run().ran == 8
    finally:
        first.shutdown()
    second = LocalExecutor(2)
    try:
        summary = env.runner_with(second).run()
        assert (summary.ran, summary.restored) == (0, 8)
        assert second._pool is None  # the pool (and its processes) start at the first submit
    finally:
        second.shutdown()


def test_the_plan_lists_every_run_after_the_runs_it_reads(env):
    plan = env.runner().plan
    position = {node.id: i for i, node in enumerate(plan.nodes)}
    assert set(position) == ALL
    for node in plan.nodes:
        assert all(position[dep.id] < position[node.id] for dep in node.upstream())


def test_param_change_reruns_stage_and_descendants_only(env):
    env.run()
    env.write(env.dag_path.read_text().replace("double: {}", "double: {params: {factor: 3}}"))
    summary = env.run()
    # double's output changed, so length re-runs; its output (length // 1000) did not: tail is
    # restored (early cutoff), and source is untouched.
    assert env.ran(summary) == {"double@a", "double@b", "length@a", "length@b"}


def test_param_change_reruns_descendants_when_output_changes(env):
    env.run()
    text = env.dag_path.read_text().replace("double: {}", "double: {params: {factor: 3}}")
    env.write(text.replace("length: {}", "length: {params: {bucket: 1}}"))
    summary = env.run()
    assert env.ran(summary) == {f"{s}@{m}" for s in ("double", "length", "tail")
                                for m in ("a", "b")}


def test_per_mesh_override_reruns_only_that_mesh(env):
    env.run()
    text = env.dag_path.read_text().replace(
        "- {id: b, path: b.txt}", "- {id: b, path: b.txt, params: {length: {bucket: 2}}}")
    env.write(text)
    summary = env.run()
    assert env.ran(summary) == {"length@b", "tail@b"}


def test_input_file_change_reruns_that_mesh_only(env):
    env.run()
    (env.root / "a.txt").write_text("alpha, changed")
    summary = env.run()
    # bucket=1000 makes length's output identical: early cutoff stops at length.
    assert env.ran(summary) == {"source@a", "double@a", "length@a"}


def test_early_cutoff_stops_at_byte_identical_output(env):
    env.write(env.dag_path.read_text().replace("length: {}", "length: {params: {bucket: 1}}"))
    env.run()
    (env.root / "a.txt").write_text("alphx")  # same length, different content
    summary = env.run()
    assert env.ran(summary) == {"source@a", "double@a", "length@a"}
    assert "tail@a" not in env.ran(summary)


def _code_env(env, body: str):
    pkg = env.root / "codepkg"
    (pkg / "sub").mkdir(parents=True, exist_ok=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "helper.py").write_text("def scale(x):\n    return x * 2\n")
    (pkg / "tail.py").write_text(textwrap.dedent(body))
    if str(env.root) not in sys.path:
        sys.path.insert(0, str(env.root))
    env.write("""
        name: code
        stages_package: codepkg
        meshes: [{id: a, generate: {n: 1}}]
        stages:
          tail: {}
    """)
    return pkg


STAGE = '''
"""Writes a number."""
from pipeline import Context, stage

from codepkg import helper


@stage(outputs={"out": "out.txt"})
def tail(ctx: Context) -> None:
    ctx.outputs["out"].write_text(str(helper.scale(21)))
'''


def _bump(path, text):
    path.write_text(text)
    st = path.stat()
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 10_000_000))


def test_code_change_reruns_but_comment_or_format_change_does_not(env):
    pkg = _code_env(env, STAGE)
    assert env.ran(env.run()) == {"tail@a"}
    assert env.ran(env.run()) == set()
    # Comments, blank lines, docstrings and formatting: no re-run.
    _bump(pkg / "tail.py", STAGE.replace('"""Writes a number."""', '"""Writes 42."""\n# note')
          .replace("str(helper.scale(21)))", "str( helper.scale( 21 ) ))  # the answer"))
    assert env.ran(env.run()) == set()
    # A real change in the stage module: re-run.
    _bump(pkg / "tail.py", STAGE.replace("scale(21)", "scale(22)"))
    assert env.ran(env.run()) == {"tail@a"}
    # A change in an imported project module: re-run.
    _bump(pkg / "helper.py", "def scale(x):\n    return x * 3\n")
    summary = env.run()
    assert env.ran(summary) == {"tail@a"}
    out = summary.nodes[0].outputs["out"]
    assert env.store.output_path(out).read_text() == "66"


def test_instances_aggregates_cross_mesh_and_optional_inputs(env):
    env.write("""
        name: t2
        stages_package: tests.engine.stages
        meshes:
          - {id: a, path: a.txt}
          - {id: b, path: b.txt}
        stages:
          source: {}
          double: {}
          triple: {stage: double, params: {factor: 3}}
          summary: {}
          summary3: {stage: summary, inputs: {data: triple.data}}
          length: {inputs: {data: {from: triple.data, mesh: a}}, meshes: [b]}
          tail: {meshes: [b]}
    """)
    summary = env.run()
    assert summary.ok
    nodes = {n.id: n for n in summary.nodes}
    assert set(nodes) == {"source@a", "source@b", "double@a", "double@b", "triple@a",
                          "triple@b", "summary@*", "summary3@*", "length@b", "tail@b"}
    read = lambda n, o: env.store.output_path(nodes[n].outputs[o]).read_text()  # noqa: E731
    assert read("summary@*", "summary") == "a: 10\nb: 8"
    assert read("summary3@*", "summary") == "a: 15\nb: 12"
    assert read("length@b", "length") == "0"  # from mesh a's triple: 15 // 1000
    assert read("tail@b", "out").endswith(" None")  # optional input absent
    manifest = env.store.read_manifest(nodes["length@b"].key)
    assert manifest["inputs"]["data"]["source"] == "triple@a.data"
    position = {n.id: i for i, n in enumerate(summary.nodes)}  # the plan's order
    for n in summary.nodes:  # aggregates and cross-mesh inputs come after what they read
        assert all(position[d.id] < position[n.id] for d in n.upstream())


def test_seed_derives_from_dag_seed_mesh_and_stage(env):
    first = {n.id: n for n in env.run().nodes}
    tail_a = env.store.output_path(first["tail@a"].outputs["out"]).read_text()
    tail_b = env.store.output_path(first["tail@b"].outputs["out"]).read_text()
    assert tail_a.split()[1] != tail_b.split()[1]
    env.write(env.dag_path.read_text().replace("seed: 3", "seed: 4"))
    assert {n.id for n in env.run().nodes if n.state == "ran"} == ALL


def test_an_instance_seed_reruns_that_instance_only_and_its_own_default_is_the_dag_seed(env):
    def tail_draws(summary) -> dict[str, str]:
        return {n.id: env.store.output_path(n.outputs["out"]).read_text().split()[1]
                for n in summary.nodes if n.id.startswith("tail")}

    first = tail_draws(env.run())
    # the DAG's own seed given as the instance's: the same keys, nothing re-runs
    env.write(BASIC.replace("  tail: {}", "  tail: {seed: 3}"))
    assert env.ran(env.run()) == set()
    # a replicate beside the original, with a seed of its own: only its runs, other draws
    env.write(BASIC + "  tail_replicate: {stage: tail, seed: 7}\n")
    summary = env.run()
    assert env.ran(summary) == {"tail_replicate@a", "tail_replicate@b"}
    draws = tail_draws(summary)
    assert {k: draws[k] for k in first} == first
    assert draws["tail_replicate@a"] not in (first["tail@a"], draws["tail_replicate@b"])
    # the replicate's seed given to the original instead: the replicate's run, restored
    env.write(BASIC.replace("  tail: {}", "  tail: {seed: 7}"))
    summary = env.run()
    assert env.ran(summary) == set()
    assert tail_draws(summary)["tail@a"] == draws["tail_replicate@a"]


def test_views_link_into_the_store(env):
    env.run()
    view = env.store.root / "views" / "t" / "a" / "double" / "parts"
    assert view.is_symlink()
    assert sorted(p.name for p in view.iterdir()) == ["part0.txt", "part1.txt"]
    assert (view / "part0.txt").read_text() == "0:alpha"
    state = json.loads((env.store.root / "dags" / "t.json").read_text())
    assert set(state["nodes"]) == ALL


def test_force_rerun_gives_identical_digests(env):
    first = {n.id: n.outputs for n in env.run().nodes}
    summary = Runner(load_dag(env.dag_path), env.store, InlineExecutor(),
                     force=["double"]).run()
    assert env.ran(summary) == {"double@a", "double@b"}
    assert {n.id: n.outputs["data"]["digest"] for n in summary.nodes if "data" in
            (n.outputs or {})} == {k: v["data"]["digest"] for k, v in first.items() if "data" in v}


def _keys(env, reuse: bool) -> dict[str, str]:
    """The key of every run as `gloss status` finds it, reusing the record's keys or not."""
    runner = env.runner()
    if not reuse:
        runner.keys.recorded = None
    return {s.node.id: s.node.key for s in runner.status()}


def _stamped(env) -> set[str]:
    """The runs whose record carries a basis stamp (see pipeline/plan.py)."""
    return {n for n, entry in env.store.read_dag_state("t")["nodes"].items() if "basis" in entry}


def test_a_rerun_reuses_recorded_keys_only_from_records_stamped_with_its_basis(env):
    env.run()
    assert _stamped(env) == ALL  # a run of the whole DAG: every record stamped
    assert _keys(env, reuse=True) == _keys(env, reuse=False)
    # A run of part of the DAG leaves the runs it did not cover recorded from older inputs: what
    # it records has no stamp, and the runs below it make their keys again.
    env.write(env.dag_path.read_text().replace("double: {}", "double: {params: {factor: 3}}"))
    assert env.ran(env.run(targets=["double"])) == {"double@a", "double@b"}
    assert _stamped(env) == ALL - {"double@a", "double@b"}
    assert env.ran(env.run()) == {"length@a", "length@b"}
    assert _stamped(env) == ALL
    # An input file whose content changes: another basis, every key made again.
    (env.root / "a.txt").write_text("alpha, longer")
    assert env.ran(env.run()) == {"source@a", "double@a", "length@a"}
    assert _keys(env, reuse=True) == _keys(env, reuse=False)
    # An upstream output restored from its manifest, not from the record (the manifest was
    # written again): the runs below it make their keys again.
    node = env.store.read_dag_state("t")["nodes"]["double@b"]
    manifest = env.store.manifest_path(node["key"])
    os.utime(manifest, ns=(manifest.stat().st_atime_ns, manifest.stat().st_mtime_ns + 1000))
    runner = env.runner()
    assert runner.run().ran == 0
    reused = {n.id for n in runner.plan.nodes if n.inputs is None}
    assert "double@b" in reused and "length@b" not in reused and "length@a" in reused
    assert _keys(env, reuse=True) == _keys(env, reuse=False)
    # A record an older engine rewrote has no stamp: its run and those below make their keys.
    state = env.store.read_dag_state("t")
    del state["nodes"]["length@a"]["basis"]
    env.store.write_dag_state("t", state)
    runner = env.runner()
    assert runner.run().ran == 0
    made = {n.id for n in runner.plan.nodes if n.inputs is not None}
    assert {"length@a", "tail@a"} <= made and "double@a" not in made
