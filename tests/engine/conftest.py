"""Helpers for engine tests: write a DAG of the test stages into tmp_path and run it."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from pipeline.dag import load_dag
from pipeline.executors import InlineExecutor
from pipeline.runner import Runner
from pipeline.store import Store

REPO = Path(__file__).resolve().parents[2]

BASIC = """
name: t
seed: 3
stages_package: tests.engine.stages
meshes:
  - {id: a, path: a.txt}
  - {id: b, path: b.txt}
stages:
  source: {}
  double: {}
  length: {}
  tail: {}
"""


class Env:
    def __init__(self, root: Path):
        self.root = root
        self.store = Store(root / "store")
        self.dag_path = root / "dag.yaml"

    def write(self, text: str, **files: str) -> Path:
        self.dag_path.write_text(textwrap.dedent(text))
        for name, content in files.items():
            (self.root / name).write_text(content)
        return self.dag_path

    def runner(self, **kw) -> Runner:
        return self.runner_with(InlineExecutor(), **kw)

    def runner_with(self, executor, **kw) -> Runner:
        return Runner(load_dag(self.dag_path), self.store, executor, **kw)

    def run(self, **kw):
        return self.runner(**kw).run()

    def ran(self, summary) -> set[str]:
        return {n.id for n in summary.nodes if n.state == "ran"}

    def command(self, *args: str, env: dict | None = None, store: Path | None = None
                ) -> tuple[list[str], dict]:
        """argv and environment of a `gloss` subprocess on this test's store."""
        full_env = {**os.environ, "PYTHONPATH": str(REPO), **(env or {})}
        argv = [sys.executable, "-m", "pipeline.cli", *args, "--store",
                str(store or self.store.root)]
        return argv, full_env

    def gloss(self, *args: str, env: dict | None = None, check: bool = False,
              store: Path | None = None) -> subprocess.CompletedProcess:
        argv, full_env = self.command(*args, env=env, store=store)
        proc = subprocess.run(argv, capture_output=True, text=True, env=full_env, cwd=self.root)
        if check and proc.returncode != 0:
            raise AssertionError(f"gloss {args} failed:\n{proc.stdout}\n{proc.stderr}")
        return proc


@pytest.fixture(autouse=True)
def own_slot_table(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """Each test's runs (and its `gloss` subprocesses) take CPU slots from a table of their own,
    not from the machine's, where other gloss processes would make them wait."""
    monkeypatch.setenv("GLOSS_SLOT_DIR", str(tmp_path / "slots"))
    monkeypatch.delenv("GLOSS_MACHINE_SLOTS", raising=False)
    return tmp_path / "slots"


@pytest.fixture
def env(tmp_path: Path) -> Env:
    e = Env(tmp_path)
    e.write(BASIC, **{"a.txt": "alpha", "b.txt": "beta"})
    return e
