"""Crash safety under fire (issue 13, item 4): the kill fuzz of bench/killfuzz.py, 10 kills, and
a check that its store checker sees each kind of damage it counts."""

from __future__ import annotations

import json
import os
from pathlib import Path

from bench.killfuzz import check_store, fuzz, write_dag
from pipeline.dag import load_dag
from pipeline.executors import InlineExecutor
from pipeline.runner import Runner
from pipeline.store import Store


def test_ten_kills_leave_nothing_corrupt_or_half_published(tmp_path: Path):
    result = fuzz(tmp_path, kills=10, seed=1)
    assert result["kills"] == 10
    assert result["corrupt"] == 0
    assert result["half_published"] == 0
    assert result["failed_runs"] == 0
    assert result["final_digests_match"] is True
    assert result["tmp_left"] == 0
    assert result["sigint_record"] is not False  # True, or the run ended before the Ctrl-C


def _records(store: Store) -> dict[str, dict]:
    manifests = (store.read_manifest(k) for k in store.all_manifest_keys())
    return {f"{m['instance']}@{m['mesh'] or '*'}": m for m in manifests}


def test_the_checker_sees_each_kind_of_damage(tmp_path: Path):
    dag = write_dag(tmp_path, 0, meshes=2)
    store = Store(tmp_path / "store")
    assert Runner(load_dag(dag), store, InlineExecutor()).run().ok
    assert check_store(store) == {"corrupt": [], "half_published": []}
    runs = _records(store)

    blob = store.blob_path(runs["summary@*"]["outputs"]["summary"]["digest"])
    blob.chmod(0o644)
    blob.write_bytes(b"flipped")  # a published file whose bytes no longer match
    piece = store.output_path(runs["burst_a@m0"]["outputs"]["pieces"]) / "piece3.bin"
    piece.unlink()  # a recorded folder missing a file
    manifest = runs["double@m1"]
    del manifest["outputs"]["parts"]  # a run recorded without one of its declared outputs
    store.manifest_path(manifest["key"]).write_text(json.dumps(manifest))
    store.manifest_path(runs["burst_b@m1"]["key"]).unlink()  # views and a DAG record, no manifest

    found = check_store(store)
    corrupt, half = "\n".join(found["corrupt"]), "\n".join(found["half_published"])
    assert "summary@* (kf0): " in corrupt and "corrupted" in corrupt
    assert "/summary.txt: content does not make its digest" in corrupt
    assert "burst_a@m0 (kf0): " in half and "piece3.bin missing" in half
    assert "/pieces: content does not make its digest" in half
    assert "double@m1: outputs ['parts'] not recorded" in half
    assert "burst_b@m1 recorded, its manifest gone" in half
    assert any(line.startswith(os.path.join("views", "kf0", "m1", "burst_b"))
               and line.endswith("visible without a manifest") for line in found["half_published"])
