"""The machine-wide CPU slot table: grants, first come first served, dead holders, the setting,
and two `gloss run` processes sharing one slot."""

from __future__ import annotations

import io
import itertools
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pipeline.dag import load_dag
from pipeline.display import PlainDisplay
from pipeline.executors import InlineExecutor
from pipeline.runner import Runner
from pipeline.slots import SlotSettingError, SlotTable, machine_slots
from pipeline.store import Store

REPO = Path(__file__).resolve().parents[2]

TIMED = """
name: timed
stages_package: tests.engine.stages
meshes: [{{id: a, path: a.txt}}, {{id: b, path: b.txt}}]
stages:
  source: {{}}
  timed: {{params: {{record: {record}, seconds: 0.3}}}}
"""


def _holder_process(folder: Path, code: str) -> subprocess.Popen:
    """A Python process that opens a 2-slot table in `folder`, runs `code` with it as `t`, says
    'ready' and sleeps until killed."""
    script = (f"import sys, time; sys.path.insert(0, {str(REPO)!r}); "
              f"from pipeline.slots import SlotTable; t = SlotTable(2, {str(folder)!r}); "
              f"{code}; print('ready', flush=True); time.sleep(60)")
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline() == "ready\n"
    return proc


def _kill(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)


def test_a_table_grants_at_most_its_slots_and_a_release_frees_them(tmp_path):
    a, b = SlotTable(2, tmp_path), SlotTable(2, tmp_path)
    both = a.try_acquire(2)
    assert both is not None and both.count == 2
    assert b.try_acquire(1) is None  # all taken
    both.release()
    both.release()  # a second release is harmless
    one = b.try_acquire(1)
    assert one is not None and one.count == 1
    assert a.try_acquire(2) is None  # only one left
    other = a.try_acquire(1)
    assert other is not None and other.count == 1
    with pytest.raises(ValueError, match="a run can take 1 to 2 slots, not 3"):
        a.try_acquire(3)


def test_waiters_are_served_first_come_first_served(tmp_path):
    holder, first, later = (SlotTable(2, tmp_path) for _ in range(3))
    grant = holder.try_acquire(2)
    assert first.try_acquire(2) is None  # first joins the line
    assert later.try_acquire(1) is None
    assert later.first_waiter == os.getpid()
    grant.release()
    assert later.try_acquire(1) is None  # slots are free, but `first` waited first
    assert first.try_acquire(2).count == 2
    assert len(list(tmp_path.glob("wait-*"))) == 1  # `first` left the line, `later` waits
    assert later.try_acquire(1) is None  # still taken by `first`


def test_slots_held_by_another_process_are_named_and_freed_when_it_is_killed(tmp_path):
    proc = _holder_process(tmp_path, "g = t.try_acquire(2)")
    table = SlotTable(2, tmp_path)
    try:
        assert table.try_acquire(1) is None
        assert table.waiting_line(1) == (f"waiting for 1 CPU slot: 2 of 2 held by other gloss "
                                         f"processes (pid {proc.pid})")
    finally:
        _kill(proc)
    grant = table.try_acquire(2)
    assert grant is not None and grant.count == 2
    assert list(tmp_path.glob("wait-*")) == []  # we left the line once served


def test_a_killed_waiter_loses_its_place_in_line(tmp_path):
    grant = SlotTable(2, tmp_path).try_acquire(2)
    proc = _holder_process(tmp_path, "assert t.try_acquire(1) is None")  # waits in line
    table = SlotTable(2, tmp_path)
    assert table.try_acquire(1) is None
    assert table.first_waiter == proc.pid
    assert table.waiting_line(1) == f"waiting for 1 CPU slot; gloss process {proc.pid} is " \
                                    "waiting first"
    _kill(proc)
    grant.release()
    assert table.try_acquire(2).count == 2
    assert list(tmp_path.glob("wait-*")) == []  # the dead waiter's file was removed


@pytest.mark.parametrize("bad", ["0", "-2", "abc", "1.5"])
def test_a_bad_machine_slots_setting_says_what_to_set(bad):
    with pytest.raises(SlotSettingError) as err:
        machine_slots({"GLOSS_MACHINE_SLOTS": bad})
    assert str(err.value) == (
        f"GLOSS_MACHINE_SLOTS={bad!r} is not a number of CPU slots: set it to a whole number of "
        "at least 1 (the CPUs all gloss processes on this machine share), or unset it to use "
        f"every CPU ({os.cpu_count()})")
    assert isinstance(err.value, ValueError)


def test_machine_slots_default_to_every_cpu():
    assert machine_slots({}) == os.cpu_count()
    assert machine_slots({"GLOSS_MACHINE_SLOTS": " 3 "}) == 3


def test_gloss_run_refuses_a_bad_machine_slots_setting(env):
    proc = env.gloss("run", "dag.yaml", env={"GLOSS_MACHINE_SLOTS": "abc"})
    assert proc.returncode == 2
    assert proc.stderr.startswith("gloss: error: GLOSS_MACHINE_SLOTS='abc' is not a number of "
                                  "CPU slots: set it to a whole number of at least 1")
    assert env.store.all_manifest_keys() == []  # nothing ran


def test_a_run_gets_as_many_threads_as_slots_and_the_key_ignores_them(env, tmp_path):
    record = tmp_path / "record.jsonl"
    env.write(TIMED.format(record=record))
    keys, threads = [], []
    for size in (1, 2):  # the stage declares 2 CPUs
        record.unlink(missing_ok=True)
        summary = Runner(load_dag(env.dag_path), Store(tmp_path / f"store-{size}"),
                         InlineExecutor(2), machine=SlotTable(size, tmp_path / f"slots-{size}")
                         ).run()
        keys.append(sorted(n.key for n in summary.nodes))
        runs = [json.loads(line) for line in record.read_text().splitlines()]
        threads.append({(r["mesh"], r["cpus"], r["omp_threads"]) for r in runs})
    assert threads == [{("a", 1, "1"), ("b", 1, "1")}, {("a", 2, "2"), ("b", 2, "2")}]
    assert keys[0] == keys[1]


def test_the_plain_display_says_why_runs_wait_at_most_every_few_seconds():
    out = io.StringIO()
    display = PlainDisplay(stream=out, every=0.2)
    display.start([])
    display.waiting("waiting for 2 CPU slots: 2 of 2 held by other gloss processes (pid 7)")
    display.waiting(None)
    display.waiting("waiting for 2 CPU slots; gloss process 8 is waiting first")  # too soon
    time.sleep(0.2)
    display.waiting("waiting for 1 CPU slot: 1 of 2 held by other gloss processes (pid 7)")
    assert out.getvalue().splitlines() == [
        "[0/0] waiting for 2 CPU slots: 2 of 2 held by other gloss processes (pid 7)",
        "[0/0] waiting for 1 CPU slot: 1 of 2 held by other gloss processes (pid 7)"]


def test_two_gloss_runs_on_one_machine_slot_never_overlap(env, tmp_path, own_slot_table,
                                                         monkeypatch):
    monkeypatch.delenv("OMP_WAIT_POLICY", raising=False)  # the workers set it
    record = tmp_path / "record.jsonl"
    env.write(TIMED.format(record=record))
    held = SlotTable(1, own_slot_table).try_acquire(1)  # so that both start by waiting
    procs = []
    for name in ("one", "two"):
        argv, full_env = env.command("run", "dag.yaml", "--jobs", "2", "--display", "plain",
                                     env={"GLOSS_MACHINE_SLOTS": "1"}, store=tmp_path / name)
        procs.append(subprocess.Popen(argv, cwd=env.root, env=full_env, stdout=subprocess.PIPE,
                                      stderr=subprocess.PIPE, text=True))
    deadline = time.monotonic() + 60
    while len(list(own_slot_table.glob("wait-*"))) < 2:  # both in line for the slot
        assert time.monotonic() < deadline, "the gloss runs never waited for the slot"
        time.sleep(0.05)
    held.release()
    outs = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    first = f"[0/4] waiting for 1 CPU slot: 1 of 1 held by other gloss processes (pid " \
            f"{os.getpid()})"  # the slot this test held
    for (_, stderr), other in zip(outs, reversed(procs), strict=True):
        assert stderr.splitlines()[0] in (first, f"{first}; gloss process {other.pid} is "
                                                 "waiting first"), stderr
    runs = sorted((json.loads(line) for line in record.read_text().splitlines()),
                  key=lambda r: r["start"])
    assert len(runs) == 4  # two meshes in each of the two stores
    for before, after in itertools.pairwise(runs):
        assert after["start"] >= before["end"], runs
    assert {(r["cpus"], r["omp_threads"], r["omp_wait_policy"]) for r in runs} == {
        (1, "1", "PASSIVE")}  # the declared 2 CPUs capped by the machine's one slot
