"""The quality benchmark: run dags/benchmark.yaml and print each method's metrics per mesh and
averaged over meshes (ablations exist for the urchin only, so they average over it alone).

    python bench/quality.py [--store artifacts] [--jobs 2] [--figure PATH]

A re-run restores what is cached, so the table can be printed again in seconds. It also writes
one picture of every mesh's methods seen from the side opposite its test view (each evaluate
report's figure side by side; default <store>/views/benchmark/opposite_sides.png). The last line is
one JSON object mapping each method (gloss, gloss_no_geometry, gloss_per_patch_attention, telea,
fsr, nearest, mean_colour, geometry_nn) to its mean swd, ssim_unseen and psnr_unseen. The
baselines are stages.baselines.registry's: UV-space Telea, FSR and nearest known texel, the mean
known colour, and geometry_nn (each unseen patch copies the known patch of nearest geometry).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
METHODS = ("gloss", "gloss_no_geometry", "gloss_per_patch_attention", "telea", "fsr", "nearest",
           "mean_colour", "geometry_nn")
KEYS = ("swd", "swd_gt", "ssim_unseen", "psnr_unseen", "ssim_opposite", "psnr_opposite")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--store", default=os.environ.get("GLOSS_STORE", str(REPO / "artifacts")))
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--dag", default=str(REPO / "dags" / "benchmark.yaml"))
    ap.add_argument("--figure", help="where to write the opposite-side picture")
    args = ap.parse_args()
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "pipeline.cli", "run", args.dag, "--store",
                           args.store, "--jobs", str(args.jobs), "--display", "plain"],
                          env={**os.environ, "PYTHONPATH": str(REPO)})
    seconds = time.perf_counter() - start
    per_mesh: dict[str, dict] = {}
    for path in sorted((Path(args.store) / "views" / "benchmark").glob("*/evaluate/metrics.json")):
        per_mesh[path.parts[-3]] = json.loads(path.read_text())["methods"]
    if not per_mesh:
        raise SystemExit("no evaluate results: see the run's failures above")
    print(f"\nbenchmark run: {seconds:.0f} s (exit {proc.returncode}), meshes: "
          f"{', '.join(per_mesh)}\n")
    header = f"{'mesh':<10} {'method':<27}" + "".join(f"{k:>14}" for k in KEYS)
    print(header)
    for mesh, methods in per_mesh.items():
        for method in METHODS:
            if method in methods:
                values = "".join(f"{_fmt(methods[method].get(k)):>14}" for k in KEYS)
                print(f"{mesh:<10} {method:<27}{values}")
    figure = _opposite_sides(Path(args.store) / "views" / "benchmark",
                             Path(args.figure) if args.figure else None)
    print(f"\nopposite-side renders of every mesh: {figure}")
    summary = {}
    print()
    for method in METHODS:
        rows = [m[method] for m in per_mesh.values() if method in m]
        if not rows:
            continue
        summary[method] = {k: _mean([r.get(k) for r in rows]) for k in
                           ("swd", "ssim_unseen", "psnr_unseen")}
        summary[method]["meshes"] = len(rows)
        print(f"{'mean':<10} {method:<27}" + "".join(
            f"{_fmt(_mean([r.get(k) for r in rows])):>14}" for k in KEYS))
    print(json.dumps(summary))


def _opposite_sides(views: Path, path: Path | None) -> Path:
    """Each mesh's evaluate figure of the methods from the opposite side, side by side."""
    from stages.figures import contact_sheet, save_png
    from stages.io.images import read_image

    figures = sorted(views.glob("*/evaluate/report/*opposite_side*.png"))
    images = [read_image(f)[..., :3] for f in figures]
    sheet = contact_sheet(images, [f.parts[-4] for f in figures], cols=len(images), tile=400)
    return save_png(path or views / "opposite_sides.png", sheet)


def _mean(values):
    xs = [v for v in values if isinstance(v, (int, float)) and math.isfinite(v)]
    return round(sum(xs) / len(xs), 5) if xs else None


def _fmt(value) -> str:
    return "-" if value is None else f"{value:.4f}"


if __name__ == "__main__":
    main()
