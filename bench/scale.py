"""Ray executor at scale: the no-op DAG of bench/noop_rerun.py (9 chained trivial stages) over
1000 meshes, through a local Ray cluster and through the local process pool.

Prints the first run and the no-op re-run through Ray, the first run through the local pool,
and Ray's scheduling overhead per task over the pool's: in total (cluster start included) and
after start-up (each executor's start measured by a one-mesh, one-stage run). The last line is
one JSON object. Each measurement is a fresh `gloss run` process, as a user would run it; with
$RAY_ADDRESS set, the Ray runs join that cluster instead of starting one.

    python bench/scale.py [--meshes 1000] [--jobs 2]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench.noop_dag import write_noop_dag
from bench.noop_rerun import gloss_run


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--meshes", type=int, default=1000)
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        dag = write_noop_dag(root / "batch", args.meshes)
        one = write_noop_dag(root / "one", 1, stages=1)
        ray_start_s, _ = gloss_run(one, root / "one-ray", args.jobs, "ray")
        local_start_s, _ = gloss_run(one, root / "one-local", args.jobs, "local")
        print(f"start + 1 task   ray {ray_start_s:8.2f} s   local {local_start_s:8.2f} s")
        ray_first_s, tasks = gloss_run(dag, root / "ray", args.jobs, "ray")
        print(f"ray first run    {ray_first_s:8.2f} s  {tasks} tasks")
        ray_noop_s, noop_tasks = gloss_run(dag, root / "ray", args.jobs, "ray")
        print(f"ray no-op re-run {ray_noop_s:8.2f} s  {noop_tasks} tasks")
        local_first_s, local_tasks = gloss_run(dag, root / "local", args.jobs, "local")
        print(f"local first run  {local_first_s:8.2f} s  {local_tasks} tasks")
    overhead_ms = 1000 * (ray_first_s - local_first_s) / tasks
    steady_ms = 1000 * ((ray_first_s - ray_start_s) - (local_first_s - local_start_s)) / (
        tasks - 1)
    print(f"ray overhead     {overhead_ms:8.2f} ms/task ({steady_ms:.2f} ms/task after start-up)")
    print(json.dumps({
        "meshes": args.meshes, "jobs": args.jobs, "tasks": tasks,
        "cluster": os.environ.get("RAY_ADDRESS", "local"),
        "ray_first_run_s": round(ray_first_s, 3), "ray_noop_s": round(ray_noop_s, 3),
        "ray_noop_tasks": noop_tasks, "local_first_run_s": round(local_first_s, 3),
        "ray_start_s": round(ray_start_s, 3), "local_start_s": round(local_start_s, 3),
        "ray_overhead_ms_per_task": round(overhead_ms, 3),
        "ray_overhead_ms_per_task_after_start": round(steady_ms, 3),
    }))


if __name__ == "__main__":
    main()
