"""Store the models of `dags/pretrain.yaml` as the shipped base models that `train` fine-tunes:

    python scripts/ship_base_model.py [--store artifacts]   (after gloss run dags/pretrain.yaml)

`make base-model` runs both. For each pretrain instance (`pretrain`, `pretrain_no_geometry`,
`pretrain_per_patch`) the model folder of the DAG's latest run becomes
`stages/model/base/<name>/` (`base`, `base_no_geometry`, `base_per_patch`): `model.safetensors`
with the weights in fp16, `config.json` as trained, and `provenance.json`: the DAG file and its
blake3 digest, the run key, the pretrain meshes, the steps, the hours the pretraining and the
whole DAG took, and the blake3 digest of the shipped weights (tests/stages/test_pretrain.py
checks the files against it).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

INSTANCES = {"pretrain": "base", "pretrain_no_geometry": "base_no_geometry",
             "pretrain_per_patch": "base_per_patch"}


def main() -> None:
    import blake3
    import torch
    from safetensors.torch import load_file, save_file

    from pipeline.dag import load_dag
    from pipeline.store import Store
    from stages.model.folder import BASE_FOLDER

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", default=os.environ.get("GLOSS_STORE", str(REPO / "artifacts")))
    ap.add_argument("--dag", default=str(REPO / "dags" / "pretrain.yaml"))
    args = ap.parse_args()
    dag = load_dag(args.dag)
    store = Store(args.store)
    nodes = store.read_dag_state(dag.name)["nodes"]
    dag_seconds = sum(store.read_manifest(n["key"])["timings"]["seconds"] for n in nodes.values())
    for instance, name in INSTANCES.items():
        node = nodes.get(f"{instance}@*")
        if node is None:
            raise SystemExit(f"{instance} has not run in {args.store}: run "
                             f"`gloss run {args.dag} --store {args.store}` first")
        manifest = store.read_manifest(node["key"])
        model = store.output_path(node["outputs"]["model"])
        target = BASE_FOLDER / name
        target.mkdir(parents=True, exist_ok=True)
        weights = {k: v.half() if v.is_floating_point() else v
                   for k, v in load_file(str(model / "model.safetensors")).items()}
        save_file(weights, str(target / "model.safetensors"))
        shipped = (target / "model.safetensors").read_bytes()
        shutil.copyfile(model / "config.json", target / "config.json")
        training = json.loads((model / "config.json").read_text())["training"]
        provenance = {
            "dag": os.path.relpath(args.dag, REPO),
            "dag_blake3": blake3.blake3(Path(args.dag).read_bytes()).hexdigest(),
            "run_key": node["key"],
            "meshes": dag.mesh_ids,
            "steps": training["steps"],
            "pretrain_hours": round(manifest["timings"]["seconds"] / 3600, 3),
            "dag_hours": round(dag_seconds / 3600, 3),
            "host": manifest.get("host"),
            "weights_blake3": blake3.blake3(shipped).hexdigest(),
            "weights_bytes": len(shipped),
            "dtype": "float16",
            "torch": torch.__version__,
        }
        (target / "provenance.json").write_text(json.dumps(provenance, indent=1) + "\n")
        print(f"{name}: {provenance['weights_bytes'] / 2**20:.2f} MB, {provenance['steps']} "
              f"steps, {provenance['pretrain_hours']:.2f} h -> {target}")


if __name__ == "__main__":
    main()
