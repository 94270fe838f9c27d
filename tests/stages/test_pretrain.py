"""Pretraining and the shipped base models: `pretrain` trains one model over several meshes,
`train` fine-tunes it (or a shipped base) and refuses a base that does not fit; the shipped files
are what their provenance says, and the pretrain DAG shares no mesh with the benchmark, the demo
or the assets."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import blake3
import pytest
import torch
from safetensors.torch import load_file

from pipeline.dag import load_dag
from pipeline.store import Store
from stages.model.folder import (
    BASE_FOLDER,
    base_identity,
    fine_tune_config,
    load_denoiser,
    shipped_base,
)

REPO = Path(__file__).resolve().parents[2]
OTHER_DAGS = sorted(p.name for p in (REPO / "dags").glob("*.yaml") if p.name != "pretrain.yaml")

TINY = """
name: tiny_pretrain
seed: 3
meshes:
  - {id: a, generate: {shape: bumpy_sphere, seed: 2, resolution: 8}}
  - {id: b, generate: {shape: urchin, seed: 4, resolution: 8}}
stages:
  prepare_mesh: {params: {texture_size: 64}}
  sample_cameras: {params: {count: 5, resolution: 64, eval_fraction: 0.2, test_fraction: 0.0}}
  render_controls: {}
  prompts: {params: {count: 5}}
  generate_views: {params: {supersample: 1}}
  delight: {}
  backproject: {}
  build_patches: {params: {patch_size: 16, patches_per_view: 8, min_known: 0.1}}
  pretrain:
    params: {steps: 6, batch_size: 4, channels: [8, 16], attention_resolutions: [8],
             eval_every: 6, eval_batches: 1, preview_steps: 1}
"""


def _run(dag: Path, store: Path) -> None:
    subprocess.run([sys.executable, "-m", "pipeline.cli", "run", str(dag), "--store", str(store),
                    "--executor", "inline", "-q"], env={**os.environ, "PYTHONPATH": str(REPO)},
                   check=True, capture_output=True, text=True)


def _spec(mesh) -> tuple:
    return tuple(sorted((mesh.generate or {}).items()))


def test_pretrain_meshes_are_none_of_the_benchmark_demo_or_asset_meshes():
    pretrain = load_dag(REPO / "dags" / "pretrain.yaml")
    ours = [pretrain.mesh(m) for m in pretrain.mesh_ids]
    assert all(m.generate is not None for m in ours), "the pretrain DAG uses generated meshes only"
    assert len({m.generate["shape"] for m in ours}) == 4  # every procedural shape
    theirs = []
    for name in OTHER_DAGS:
        dag = load_dag(REPO / "dags" / name)
        theirs += [dag.mesh(m) for m in dag.mesh_ids]
    assert any(m.generate is None for m in theirs)  # the asset meshes are files, never generated
    used = {(m.generate["shape"], m.generate["seed"]) for m in theirs if m.generate}
    for mesh in ours:
        assert (mesh.generate["shape"], mesh.generate["seed"]) not in used, mesh.id
        assert _spec(mesh) not in {_spec(m) for m in theirs}


@pytest.mark.parametrize("name", ["base", "base_no_geometry", "base_per_patch"])
def test_the_shipped_base_models_are_what_their_provenance_says(name):
    folder = BASE_FOLDER / name
    provenance = json.loads((folder / "provenance.json").read_text())
    weights = (folder / "model.safetensors").read_bytes()
    assert blake3.blake3(weights).hexdigest() == provenance["weights_blake3"]
    assert len(weights) == provenance["weights_bytes"] <= 16 * 2**20
    dag = REPO / provenance["dag"]
    assert dag == REPO / "dags" / "pretrain.yaml"
    assert blake3.blake3(dag.read_bytes()).hexdigest() == provenance["dag_blake3"], (
        "dags/pretrain.yaml changed since the base models were made: run `make base-model`")
    assert provenance["meshes"] == load_dag(dag).mesh_ids
    assert provenance["pretrain_hours"] > 0 and provenance["steps"] > 0
    assert {t.dtype for t in load_file(str(folder / "model.safetensors")).values()} == {
        torch.float16}
    model = load_denoiser(folder)  # the weights fit the recorded config
    geometry = name != "base_no_geometry"
    attention = "per_patch" if "per_patch" in name else "batch"
    assert (model.config.geometry, model.config.attention) == (geometry, attention)
    assert shipped_base(geometry, attention) == folder
    # a model fine-tuned from it names it by name and digest, not by this machine's path
    assert base_identity(folder) == {"init": f"shipped:{name}",
                                     "init_blake3": provenance["weights_blake3"]}


def test_a_base_outside_the_package_is_named_as_given(tmp_path):
    assert base_identity(None) == {"init": "scratch"}
    copy = tmp_path / "base"  # the shipped base's files, but not the shipped folder
    copy.mkdir()
    weights = (BASE_FOLDER / "base" / "model.safetensors").read_bytes()
    (copy / "model.safetensors").write_bytes(weights)
    assert base_identity(copy) == {"init": str(copy),
                                   "init_blake3": blake3.blake3(weights).hexdigest()}


@pytest.mark.slow
def test_pretrain_over_two_meshes_then_fine_tune(tmp_path):
    dag = tmp_path / "tiny.yaml"
    dag.write_text(TINY)
    store = tmp_path / "store"
    _run(dag, store)
    s = Store(store)
    node = s.read_dag_state("tiny_pretrain")["nodes"]["pretrain@*"]
    base = s.output_path(node["outputs"]["model"])
    assert json.loads((base / "config.json").read_text())["training"]["init"] == "scratch"
    log = s.log_path(node["key"]).read_text()
    assert "2 meshes" in log
    # fine-tune it in a DAG that has both: train's base input wires to pretrain.model, and a
    # tiny learning rate keeps the weights at the base's
    fine = tmp_path / "fine.yaml"
    fine.write_text(TINY.replace("tiny_pretrain", "tiny_fine") + """
  train: {params: {steps: 2, batch_size: 4, lr: 1.0e-9, eval_every: 2, eval_batches: 1,
                   preview_steps: 1}}
""")
    _run(fine, store)
    out = Store(store).read_dag_state("tiny_fine")["nodes"]
    assert out["pretrain@*"]["key"] == node["key"]  # restored, not retrained
    tuned = s.output_path(out["train@a"]["outputs"]["model"])
    a, b = load_file(str(base / "model.safetensors")), load_file(str(tuned / "model.safetensors"))
    assert a.keys() == b.keys()
    assert max(float((a[k] - b[k]).abs().max()) for k in a) < 1e-4
    training = json.loads((tuned / "config.json").read_text())["training"]
    assert training["init"] == str(base)
    assert training["init_blake3"] == blake3.blake3(
        (base / "model.safetensors").read_bytes()).hexdigest()
    # a wired base with init scratch is a contradiction
    contradiction = tmp_path / "contradiction.yaml"
    contradiction.write_text(fine.read_text().replace("tiny_fine", "tiny_bad").replace(
        "lr: 1.0e-9,", "lr: 1.0e-9, init: scratch,"))
    run = subprocess.run([sys.executable, "-m", "pipeline.cli", "run", str(contradiction),
                          "--store", str(store), "--executor", "inline", "-q"],
                         env={**os.environ, "PYTHONPATH": str(REPO)}, capture_output=True,
                         text=True)
    assert run.returncode == 1
    bad = Store(store).read_dag_state("tiny_bad")["nodes"]
    assert "train@a" not in bad or "outputs" not in bad["train@a"]


def test_a_base_that_does_not_fit_is_refused(tmp_path):
    from stages.model.config import ModelConfig
    from stages.model.folder import load_weights, save_denoiser
    from stages.model.objective import make_objective
    from stages.model.training import build_model

    config = ModelConfig(patch_size=16, channels=(8, 16), attention_resolutions=(8,), heads=2,
                         embed_dim=32, reference_size=16)
    save_denoiser(tmp_path, build_model(config), make_objective("posterior_flow"))
    runtime = {"attention": "batch", "attention_group": 0}
    tuned = fine_tune_config(tmp_path, 32, runtime)
    assert tuned.patch_size == 32 and tuned.attention_resolutions == (16,)  # same level attends
    assert tuned.attention_levels == config.attention_levels
    with pytest.raises(ValueError, match=r"channels \(8, 32\) differs from the base model's"):
        fine_tune_config(tmp_path, 16, runtime, channels=(8, 32))
    with pytest.raises(ValueError, match=r"attention_resolutions \(16,\) differs"):
        fine_tune_config(tmp_path, 16, runtime, attention_resolutions=(16,))
    with pytest.raises(ValueError, match="24 px does not keep its attention levels"):
        fine_tune_config(tmp_path, 24, runtime)
    with pytest.raises(ValueError, match="trained with objective 'posterior_flow', not 'flow'"):
        load_weights(build_model(config), tmp_path, make_objective("flow"))
    with pytest.raises(ValueError, match="no base model is shipped for geometry off and"):
        shipped_base(False, "per_patch")
