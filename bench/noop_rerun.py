"""Engine overhead: 9 chained trivial per-mesh stages over 1000 meshes.

Prints the first run, a no-op re-run, a re-run after changing stage 5's parameter and a re-run
after changing one mesh's input file (wall seconds and jobs executed); the last line is one JSON
object. Each measurement is a fresh `gloss run` process, as a user would run it.

    python bench/noop_rerun.py [--meshes 1000] [--jobs 2]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench.noop_dag import write_noop_dag

REPO = Path(__file__).resolve().parents[1]


def gloss_run(dag: Path, store: Path, jobs: int, executor: str = "local") -> tuple[float, int]:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "pipeline.cli", "run", str(dag), "--store",
                           str(store), "--jobs", str(jobs), "--executor", executor, "-q"],
                          capture_output=True, text=True, env=env)
    seconds = time.perf_counter() - start
    if proc.returncode != 0:
        raise SystemExit(f"gloss run failed:\n{proc.stdout}\n{proc.stderr}")
    ran = int(re.search(r"ran=(\d+)", proc.stdout).group(1))
    return seconds, ran


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--meshes", type=int, default=1000)
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        dag = write_noop_dag(root, args.meshes)
        store = root / "store"
        first_s, first_jobs = gloss_run(dag, store, args.jobs)
        print(f"first run        {first_s:8.2f} s  {first_jobs} jobs")
        noop_s, noop_jobs = gloss_run(dag, store, args.jobs)
        print(f"no-op re-run     {noop_s:8.2f} s  {noop_jobs} jobs")
        write_noop_dag(root, args.meshes, p5=1)
        param_s, param_jobs = gloss_run(dag, store, args.jobs)
        print(f"stage 5 param    {param_s:8.2f} s  {param_jobs} jobs")
        (root / "meshes" / "m00007.obj").write_text("v 7 7 7\n")
        one_s, one_jobs = gloss_run(dag, store, args.jobs)
        print(f"one input file   {one_s:8.2f} s  {one_jobs} jobs")
    print(json.dumps({"meshes": args.meshes, "jobs": args.jobs,
                      "first_run_s": round(first_s, 3), "first_run_jobs": first_jobs,
                      "noop_s": round(noop_s, 3), "param_change_s": round(param_s, 3),
                      "param_change_jobs": param_jobs, "one_input_s": round(one_s, 3),
                      "one_input_jobs": one_jobs}))


if __name__ == "__main__":
    main()
