"""A running stage's time left: measured over this run's work, at its recent pace."""

from __future__ import annotations

import json
import logging

import pytest

from pipeline import context
from pipeline.context import Progress
from pipeline.display import _inner


class Clock:
    def __init__(self):
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture
def clock(monkeypatch):
    c = Clock()
    monkeypatch.setattr(context.time, "monotonic", c)
    return c


def _steps(progress: Progress, clock: Clock, count: int, seconds: float) -> None:
    for _ in range(count):
        clock.now += seconds
        progress.advance()


def test_a_resumed_run_counts_only_its_own_steps(clock, tmp_path):
    path = tmp_path / "p.json"
    progress = Progress(path, logging.getLogger("t"), 4000, "steps", done=1750)
    assert progress.left() is None  # no step done in this run yet
    _steps(progress, clock, 10, 0.25)
    assert progress.done == 1760
    assert progress.left() == pytest.approx(2240 * 0.25)  # not 2240 * 2.5 s / 1760
    state = json.loads(path.read_text())
    assert state["left"] == pytest.approx(2240 * 0.25)
    assert _inner(state) == "steps 1760/4000  (9m20s left)"


def test_the_pace_is_the_recent_one_when_a_run_slows_down(clock):
    progress = Progress(None, logging.getLogger("t"), 200, "steps")
    _steps(progress, clock, 100, 1.0)  # 100 s at 1 s a step
    _steps(progress, clock, 59, 5.55)  # then another process takes the CPU: 5.55 s a step
    # 41 steps to go at 0.18 steps/s: about 228 s, not the 110 s of the run's mean pace
    assert progress.left() == pytest.approx(41 * 5.55, rel=0.02)


def _node(instance: str, mesh: str, seconds: float = 0.0):
    from types import SimpleNamespace

    return SimpleNamespace(instance=SimpleNamespace(name=instance), id=f"{instance}@{mesh}",
                           state="ran", seconds=seconds, last_seconds=None)


def test_the_overall_eta_counts_running_stages_before_any_finished():
    from pipeline.display import _Eta, _fmt_eta

    nodes = [_node("train", "a"), _node("train", "b"), _node("export", "a")]
    eta = _Eta(nodes, slots=1)
    assert _fmt_eta(eta.eta()) == "ETA ?"  # nothing finished and nothing measured yet
    running = {"train@a": {"left": 90.0}}
    # train@a has 90 s left; train@b and export have no timing yet: a lower bound
    assert _fmt_eta(eta.eta(running)) == "ETA >1m30s"
    eta.done(_node("train", "a", seconds=120.0))
    assert _fmt_eta(eta.eta({"train@b": {"left": 30.0}})) == "ETA >0m30s"
    eta.done(_node("train", "b", seconds=100.0))
    eta.done(_node("export", "a", seconds=1.0))
    assert eta.eta() is None  # nothing left to estimate


def test_before_a_stage_runs_here_the_eta_takes_its_last_runs_in_this_dag():
    from pipeline.display import _Eta

    nodes = [_node("train", "a"), _node("train", "b"), _node("export", "a")]
    nodes[0].last_seconds, nodes[2].last_seconds = 60.0, 2.0  # train@b: no record
    eta = _Eta(nodes, slots=1)
    assert eta.eta() == (122.0, True)  # both trains at train@a's 60 s, export 2 s
    eta.done(_node("train", "a", seconds=30.0))  # measured here: the measurement wins
    assert eta.eta() == (32.0, True)


def test_the_runner_reads_the_last_seconds_of_a_few_runs_per_instance(env):
    import json

    env.run()
    recorded = env.store.read_dag_state("t")["nodes"]
    seconds = {node: json.loads(env.store.manifest_path(r["key"]).read_text())["timings"]
               ["seconds"] for node, r in recorded.items()}
    env.write(env.dag_path.read_text().replace("double: {}", "double: {params: {factor: 3}}"))
    runner = env.runner()
    runner._last_seconds(per_instance=1)
    by_id = runner.plan.by_id()
    for instance in ("source", "double", "length", "tail"):
        got = {m: by_id[f"{instance}@{m}"].last_seconds for m in "ab"}
        assert got["a"] == pytest.approx(seconds[f"{instance}@a"]) and got["b"] is None
    summary = runner.run()  # and the run goes on as before
    assert env.ran(summary) == {"double@a", "double@b", "length@a", "length@b"}


def test_a_new_dag_over_the_store_takes_the_last_seconds_of_the_other_dags(env):
    env.run()
    recorded = env.store.read_dag_state("t")["nodes"]
    env.write(env.dag_path.read_text().replace("name: t", "name: scratch").replace(
        "double: {}", "double: {params: {factor: 3}}"))
    runner = env.runner()
    assert runner.dag.name == "scratch" and not runner.state["nodes"]
    runner._last_seconds()
    for node in runner.plan.nodes:
        manifest = env.store.read_manifest(recorded[node.id]["key"])
        assert node.last_seconds == pytest.approx(manifest["timings"]["seconds"])


def test_the_overall_eta_is_never_below_the_longest_running_run():
    from pipeline.display import _Eta

    eta = _Eta([_node("train", "a"), _node("train", "b")], slots=2)
    assert eta.eta({"train@a": {"left": 50.0}}) == (50.0, False)  # not 50 s over two slots
    assert eta.eta({"train@a": {"left": 50.0}, "train@b": {"left": 30.0}}) == (50.0, True)
