"""A session-wide run of the smoke DAG's data-generation part, shared by the stage tests."""

from __future__ import annotations

from pathlib import Path

import pytest

from pipeline import Params
from pipeline.dag import load_dag
from pipeline.executors import InlineExecutor
from pipeline.runner import Runner
from pipeline.store import Store

REPO = Path(__file__).resolve().parents[2]


def smoke_params(instance: str) -> Params:
    """The parameters the smoke DAG gives `instance` on its mesh (the tests follow its sizes)."""
    return load_dag(REPO / "dags" / "smoke.yaml").params_for(instance, "urchin")


class Smoke:
    def __init__(self, store: Store, summary):
        self.store, self.summary = store, summary
        self.nodes = {n.instance.name: n for n in summary.nodes}

    def path(self, instance: str, output: str) -> Path:
        return self.store.output_path(self.nodes[instance].outputs[output])


def run_smoke(store_root: Path, targets: list[str]) -> Smoke:
    store = Store(store_root)
    summary = Runner(load_dag(REPO / "dags" / "smoke.yaml"), store, InlineExecutor(),
                     targets=targets).run()
    assert summary.ok, [(n.id, n.error, n.log) for n in summary.failures]
    return Smoke(store, summary)


@pytest.fixture(scope="session")
def smoke_data(tmp_path_factory) -> Smoke:
    """The smoke DAG up to build_patches, in a fresh store."""
    return run_smoke(tmp_path_factory.mktemp("smoke_data"), ["build_patches"])
