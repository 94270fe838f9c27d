"""Run one stage function directly on given input paths (no store, no DAG): for stage tests."""

from __future__ import annotations

import logging
from pathlib import Path

from pipeline import Context, MeshEntry, Stage


def run_stage(stage: Stage, params, inputs: dict, folder: Path, mesh: str = "m",
              seed: int = 7) -> dict[str, Path]:
    """Call `stage` with fresh output paths under `folder`; returns them."""
    outputs = {}
    for name, filename in stage.outputs.items():
        outputs[name] = folder / filename.rstrip("/")
        if filename.endswith("/"):
            outputs[name].mkdir(parents=True)
        else:
            outputs[name].parent.mkdir(parents=True, exist_ok=True)
    ctx = Context(params=params, inputs=inputs, outputs=outputs, mesh=MeshEntry(mesh),
                  meshes=[], seed=seed, scratch_dir=folder / "scratch",
                  log=logging.getLogger(f"test.{stage.name}"))
    stage.fn(ctx)
    return outputs
