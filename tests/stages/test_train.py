"""The train stage: a killed `gloss run` resumes from its checkpoint and ends with the same
weights as an uninterrupted run; the outputs hold the model and its report."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from pipeline.store import Store

REPO = Path(__file__).resolve().parents[2]

TINY = """
name: tiny
seed: 5
meshes:
  - id: ball
    generate: {shape: bumpy_sphere, seed: 2, resolution: 8}
stages:
  prepare_mesh: {params: {texture_size: 64}}
  sample_cameras: {params: {count: 5, resolution: 64, eval_fraction: 0.2, test_fraction: 0.2}}
  render_controls: {}
  prompts: {params: {count: 5}}
  generate_views: {params: {supersample: 1}}
  delight: {}
  backproject: {}
  build_patches: {params: {patch_size: 16, patches_per_view: 8, min_known: 0.1}}
  train:
    params: {steps: STEPS, batch_size: 4, init: scratch, channels: [8, 16],
             attention_resolutions: [8], checkpoint_every: 25, eval_every: 100,
             eval_batches: 1, preview_steps: 2}
"""


def _gloss(dag: Path, store: Path, wait: bool = True):
    argv = [sys.executable, "-m", "pipeline.cli", "run", str(dag), "--store", str(store),
            "--executor", "inline", "-q"]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    if wait:
        return subprocess.run(argv, env=env, capture_output=True, text=True, check=True)
    return subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)


def _train_manifest(store: Store) -> dict:
    (manifest,) = [m for k in store.all_manifest_keys()
                   if (m := store.read_manifest(k))["stage"] == "train"]
    return manifest


@pytest.mark.slow
def test_killed_training_resumes_and_equals_uninterrupted(tmp_path):
    dag = tmp_path / "tiny.yaml"
    dag.write_text(TINY.replace("STEPS", "400"))
    store = tmp_path / "store"
    # 1. Start, wait for the first training checkpoint, then kill -9 the whole run.
    proc = _gloss(dag, store, wait=False)
    deadline = time.monotonic() + 300
    checkpoint = None
    while time.monotonic() < deadline and proc.poll() is None:
        found = sorted((store / "scratch").glob("*/step-*.json"))
        if found:
            checkpoint = found[-1]
            break
        time.sleep(0.02)
    assert checkpoint is not None, "training finished or failed before its first checkpoint"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not [k for k in Store(store).all_manifest_keys()
                if Store(store).read_manifest(k)["stage"] == "train"]
    # 2. The next run resumes from the checkpoint.
    _gloss(dag, store)
    resumed = _train_manifest(Store(store))
    log = (store / resumed["log"]).read_text()
    assert "resumed from step" in log
    # 3. An uninterrupted run in a fresh store ends with the same weights.
    fresh = tmp_path / "fresh"
    _gloss(dag, fresh)
    uninterrupted = _train_manifest(Store(fresh))
    assert uninterrupted["key"] == resumed["key"]
    a = load_file(str(Store(store).output_path(resumed["outputs"]["model"]) /
                      "model.safetensors"))
    b = load_file(str(Store(fresh).output_path(uninterrupted["outputs"]["model"]) /
                      "model.safetensors"))
    assert a.keys() == b.keys()
    assert max(float((a[k] - b[k]).abs().max()) for k in a) <= 1e-6
    # 4. The report: loss curve, sample grid, metrics with raw and EMA validation.
    report = Store(store).output_path(resumed["outputs"]["report"])
    assert (report / "loss_curve.png").stat().st_size > 1000
    assert (report / "samples.png").stat().st_size > 1000
    metrics = json.loads((report / "metrics.json").read_text())
    assert metrics["steps"] == 400 and metrics["val_loss_ema"] > 0
    config = json.loads((Store(store).output_path(resumed["outputs"]["model"]) /
                         "config.json").read_text())
    assert config["model"]["channels"] == [8, 16] and config["model"]["patch_size"] == 16
    assert config["training"]["prior"] == "mixed"  # the default, with geometry_prior 8
    assert torch.isfinite(next(iter(a.values()))).all()


@pytest.mark.slow
def test_prior_dropout_reaches_the_batches_and_the_model_folder_records_it(tmp_path):
    store = tmp_path / "store"
    for dropout in (0.0, 1.0):
        dag = tmp_path / f"dropout_{dropout}.yaml"
        dag.write_text(TINY.replace("name: tiny", f"name: tiny_{int(dropout)}")
                       .replace("STEPS", "20")
                       .replace("preview_steps: 2", f"preview_steps: 2, prior_dropout: {dropout}"))
        _gloss(dag, store)
    s = Store(store)
    runs = [m for k in s.all_manifest_keys() if (m := s.read_manifest(k))["stage"] == "train"]
    assert len(runs) == 2 and runs[0]["key"] != runs[1]["key"]
    folders = {}
    for run in runs:
        folder = s.output_path(run["outputs"]["model"])
        training = json.loads((folder / "config.json").read_text())["training"]
        assert training["prior"] == "mixed"
        folders[training["prior_dropout"]] = folder
    assert set(folders) == {0.0, 1.0}
    # the data upstream is one run's (restored); only the batches' hole fill differs
    assert len([k for k in s.all_manifest_keys()
                if s.read_manifest(k)["stage"] == "build_patches"]) == 1
    a, b = (load_file(str(folders[d] / "model.safetensors")) for d in (0.0, 1.0))
    assert max(float((a[k] - b[k]).abs().max()) for k in a) > 1e-6
