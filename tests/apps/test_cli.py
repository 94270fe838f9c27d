"""`gloss fill`: a fill outside a DAG run, pinned, its outputs printed."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from pipeline.store import Store
from stages.apps.artifacts import read_texture_folder
from stages.apps.cli import register

DAG = """
name: fills
seed: 3
stages_package: tests.apps.stages
meshes:
  - id: ball
    generate: {size: 48}
stages:
  prepare_mesh: {}
  train: {}
  make_brush: {params: {source: mesh, patches: 4, resolution: 16}}
"""


def _gloss_fill(*argv: str) -> int:
    parser = argparse.ArgumentParser(prog="gloss")
    store = argparse.ArgumentParser(add_help=False)
    store.add_argument("--store")
    register(parser.add_subparsers(dest="command", required=True), store)
    args = parser.parse_args(["fill", *argv])
    return args.fn(args)


@pytest.fixture
def dag(tmp_path):
    (tmp_path / "dag.yaml").write_text(DAG)
    (tmp_path / "faces.txt").write_text("0 1 2 3 4 5 6 7 8 9 10 11")
    return tmp_path


FAST = ["--set", "steps=2", "--set", "sync_steps=1", "--set", "renoise_steps=2"]


def test_gloss_fill_runs_a_pinned_fill_and_prints_its_outputs(dag, capsys):
    store = dag / "store"
    argv = [
        str(dag / "dag.yaml"),
        "--mesh",
        "ball",
        "--faces",
        str(dag / "faces.txt"),
        "--store",
        str(store),
        *FAST,
    ]
    assert _gloss_fill(*argv) == 0
    out = capsys.readouterr().out
    assert out.startswith("fill of ball: run ") and "(pinned)" in out
    lines = out.splitlines()
    texture = next(line.split(": ", 1)[1] for line in lines if line.startswith("  texture: "))
    assert "outputs/" in texture
    result = read_texture_folder(Path.cwd() / texture)  # printed relative to the working folder
    assert result.albedo.shape == (48, 48, 3) and result.coverage["empty"] == 0.0
    assert any("preview" in line for line in lines)
    pins = Store(store).pins()
    assert len(pins) >= 1 and all(
        "gloss_fill" in note or "outside a DAG" in note for note in pins.values()
    )
    # the same fill again is restored from the store, under the same run key
    assert _gloss_fill(*argv) == 0
    again = capsys.readouterr().out
    assert again.splitlines()[0] == lines[0]


def test_gloss_fill_reports_bad_wiring_and_parameters(dag, capsys):
    base = [
        str(dag / "dag.yaml"),
        "--mesh",
        "ball",
        "--faces",
        str(dag / "faces.txt"),
        "--store",
        str(dag / "store"),
    ]
    assert _gloss_fill(*base, "--brush", "brushes") == 2
    assert (
        "has no instance 'brushes' to take the brush from; name the instance with --brush"
        in capsys.readouterr().err
    )
    assert _gloss_fill(*base, "--set", "blend_margin=-1") == 2
    assert "blend_margin" in capsys.readouterr().err
    assert _gloss_fill(*base[:2], "ballz", *base[3:]) == 2
    assert "no mesh 'ballz'" in capsys.readouterr().err
    assert _gloss_fill(*base[:3], "--faces", str(dag / "missing.txt"), *base[5:]) == 2
    assert "faces file not found" in capsys.readouterr().err


def test_a_failing_fill_names_its_log(dag, capsys):
    (dag / "faces.txt").write_text("0 1 999999")
    argv = [
        str(dag / "dag.yaml"),
        "--mesh",
        "ball",
        "--faces",
        str(dag / "faces.txt"),
        "--store",
        str(dag / "store"),
        *FAST,
    ]
    assert _gloss_fill(*argv) == 1
    err = capsys.readouterr().err
    assert "gloss_fill@ball failed: ValueError: faces out of range" in err and "log:" in err


def test_gloss_fill_in_process_exits_without_binding_leak_reports(dag):
    """The fill runs inside the `gloss` process; at exit its extension objects are freed, not
    reported by OpenImageIO's bindings as leaks (the engine froze the collector at exit)."""
    import os
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[2]
    run = subprocess.run(
        [sys.executable, "-m", "pipeline.cli", "fill", str(dag / "dag.yaml"), "--mesh", "ball",
         "--faces", str(dag / "faces.txt"), "--store", str(dag / "store"), *FAST],
        capture_output=True, text=True, cwd=root, timeout=300,
        env={**os.environ, "PYTHONPATH": str(root), "GLOSS_SLOT_DIR": str(dag / "slots")})
    assert run.returncode == 0, run.stderr
    assert run.stdout.startswith("fill of ball: run ")
    assert "leaked" not in run.stderr, run.stderr[-2000:]
