"""Sharing one machine: two `gloss run`s of the smoke DAG side by side, and a training step beside
a process that burns every CPU.

1. Two runs of the DAG, each in a fresh temporary store, started together; then the same two
   one after the other. `ratio` = together_s / sequential_s (goal <= 1.25): two runs sharing
   the machine's CPU slots cost little more than taking turns, where two runs that each size
   their threads to every CPU would oversubscribe it.
2. The DAG's `train` alone (forced to re-run in a store where its inputs are cached), then
   again beside a process doing numpy matmuls on every core. Seconds per training step are the
   train run's seconds (from its manifest: the whole stage, evaluation and report included)
   over its steps; `train_slowdown` = beside / alone (goal <= 2.5).

All runs share a slot table of their own (GLOSS_SLOT_DIR in the temporary folder), so other
gloss processes on the machine take no part. Progress goes to stdout; the last line is one JSON
object {together_s, sequential_s, ratio, train_s_per_step_alone, train_s_per_step_beside_burner,
train_slowdown}.

    python bench/share.py [--dag dags/smoke.yaml] [--jobs N]   # four smoke runs + two trains
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from pipeline.store import Store  # noqa: E402
from pipeline.worker import THREAD_ENV  # noqa: E402

TRAIN = "train"
BURN = ("import numpy as np\n"
        "a = np.random.default_rng(0).random((1500, 1500))\n"
        "while True:\n"
        "    a @ a\n")


def start_run(dag: Path, store: Path, env: dict, jobs: int | None,
              *extra: str) -> subprocess.Popen:
    """A `gloss run` of `dag` into `store`, printing only its summary line."""
    argv = [sys.executable, "-m", "pipeline.cli", "run", str(dag), *extra, "--store", str(store),
            "-q"] + (["--jobs", str(jobs)] if jobs else [])
    return subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def finish(proc: subprocess.Popen) -> None:
    out, err = proc.communicate()
    if proc.returncode != 0:
        raise SystemExit(f"gloss run failed (exit {proc.returncode}):\n{out}\n{err}")


def two_runs(dag: Path, stores: list[Path], env: dict, jobs: int | None,
             together: bool) -> float:
    """Wall seconds of a run into each of `stores`, all started at once or one after another."""
    start = time.perf_counter()
    if together:
        for proc in [start_run(dag, s, env, jobs) for s in stores]:
            finish(proc)
    else:
        for store in stores:
            finish(start_run(dag, store, env, jobs))
    return time.perf_counter() - start


def train_s_per_step(dag: Path, store: Path, env: dict, jobs: int | None) -> float:
    """Re-run the DAG's train (its inputs cached in `store`) and return its seconds per step."""
    finish(start_run(dag, store, env, jobs, TRAIN, "--force", TRAIN))
    dag_state = Store(store).read_dag_state(yaml.safe_load(dag.read_text())["name"])
    (node,) = [v for k, v in dag_state["nodes"].items() if k.split("@")[0] == TRAIN]
    manifest = Store(store).read_manifest(node["key"])
    return manifest["timings"]["seconds"] / manifest["fields"]["params"]["steps"]


def start_burner() -> subprocess.Popen:
    """A process doing matmuls on every core (BLAS threads = CPUs, whatever this shell says)."""
    cpus = str(os.cpu_count() or 1)
    env = {**os.environ, **dict.fromkeys(THREAD_ENV, cpus)}
    return subprocess.Popen([sys.executable, "-c", BURN], env=env)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dag", type=Path, default=REPO / "dags" / "smoke.yaml",
                    help="the DAG to run (default: dags/smoke.yaml); it needs a `train` stage")
    ap.add_argument("--jobs", type=int, default=None,
                    help="--jobs of each gloss run (default: theirs, every CPU)")
    args = ap.parse_args()
    dag = args.dag.resolve()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        env = {**os.environ, "PYTHONPATH": str(REPO), "GLOSS_SLOT_DIR": str(root / "slots")}
        print(f"two runs of {dag.name} together ...", flush=True)
        together_s = two_runs(dag, [root / "together-1", root / "together-2"], env, args.jobs,
                              together=True)
        print(f"  together   {together_s:8.1f} s", flush=True)
        print("the same two one after the other ...", flush=True)
        sequential = [root / "sequential-1", root / "sequential-2"]
        sequential_s = two_runs(dag, sequential, env, args.jobs, together=False)
        print(f"  sequential {sequential_s:8.1f} s   ratio {together_s / sequential_s:.3f}",
              flush=True)
        print(f"{TRAIN} alone ...", flush=True)
        alone = train_s_per_step(dag, sequential[0], env, args.jobs)
        print(f"  {alone:.4f} s/step", flush=True)
        print(f"{TRAIN} beside a process burning every CPU ...", flush=True)
        burner = start_burner()
        try:
            time.sleep(1.0)  # let it spin up its threads
            beside = train_s_per_step(dag, sequential[0], env, args.jobs)
        finally:
            burner.kill()
            burner.wait()
        print(f"  {beside:.4f} s/step   slowdown {beside / alone:.2f}", flush=True)
    print(json.dumps({
        "dag": dag.name, "jobs": args.jobs, "cpus": os.cpu_count(),
        "together_s": round(together_s, 2), "sequential_s": round(sequential_s, 2),
        "ratio": round(together_s / sequential_s, 3),
        "train_s_per_step_alone": round(alone, 4),
        "train_s_per_step_beside_burner": round(beside, 4),
        "train_slowdown": round(beside / alone, 3),
    }))


if __name__ == "__main__":
    main()
