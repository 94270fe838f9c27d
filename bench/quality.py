"""The quality benchmark: run dags/benchmark.yaml and print each method's metrics per mesh, their
means over meshes, and the verdict on the claim (gloss best on swd, ssim_unseen and psnr_unseen).

    python bench/quality.py [--quick] [--store artifacts] [--jobs 2] [--figure PATH]

`--quick` runs dags/quick.yaml instead (two meshes, short fine-tunes, about 15 minutes): for
iterating on levers. A re-run restores what is cached, so the tables print again in seconds. It
also writes one picture of every mesh's methods seen from the side opposite its test view (each
evaluate report's figure side by side; default <store>/views/<dag>/opposite_sides.png).

Methods: gloss and its two ablations (gloss_no_geometry, gloss_per_patch_attention, on the
meshes the DAG runs them for), and the baselines of stages.baselines.registry: UV-space Telea,
FSR and nearest known texel, the mean known colour, geometry_nn (each unseen patch copies the
known patch of nearest geometry), surface_knn (each unseen texel the mean colour of the known
texels of nearest curvature and occlusion) and surface_kriging (the same plus its residual on
the known texels kriged into the unseen ones beside them). An ablation is compared with gloss
on its own meshes. Beside them each mesh's ground truth scored as a method on swd
(`truth_swd`: what a perfect completion would score, since swd compares with the known patches,
not the truth), and a verdict line naming the methods that score below it. The last line is one
JSON object mapping each method to its mean swd, ssim_unseen and psnr_unseen (and how many
meshes it ran on).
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
sys.path.insert(0, str(REPO))
from stages.metrics.ranking import BETTER  # noqa: E402

METHODS = ("gloss", "gloss_no_geometry", "gloss_per_patch_attention", "telea", "fsr", "nearest",
           "mean_colour", "geometry_nn", "surface_knn", "surface_kriging")
ABLATIONS = ("gloss_no_geometry", "gloss_per_patch_attention")
UV_BASELINES = ("telea", "fsr", "nearest")
KEYS = ("swd", "swd_gt", "ssim_unseen", "psnr_unseen", "ssim_opposite", "psnr_opposite")
CLAIM = ("swd", "ssim_unseen", "psnr_unseen")


def main() -> None:
    from pipeline.dag import load_dag

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", default=os.environ.get("GLOSS_STORE", str(REPO / "artifacts")))
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--quick", action="store_true", help="run dags/quick.yaml (two meshes)")
    ap.add_argument("--dag", help="another benchmark DAG (default dags/benchmark.yaml)")
    ap.add_argument("--figure", help="where to write the opposite-side picture")
    args = ap.parse_args()
    dag = Path(args.dag or REPO / "dags" / ("quick.yaml" if args.quick else "benchmark.yaml"))
    name = load_dag(dag).name
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "pipeline.cli", "run", str(dag), "--store",
                           args.store, "--jobs", str(args.jobs), "--display", "plain"],
                          env={**os.environ, "PYTHONPATH": str(REPO)})
    seconds = time.perf_counter() - start
    views = Path(args.store) / "views" / name
    results = {p.parts[-3]: json.loads(p.read_text())
               for p in sorted(views.glob("*/evaluate/metrics.json"))}
    per_mesh = {mesh: r["methods"] for mesh, r in results.items()}
    truth = {mesh: r.get("truth_swd") for mesh, r in results.items()}
    if not per_mesh:
        raise SystemExit("no evaluate results: see the run's failures above")
    print(f"\n{name} run: {seconds:.0f} s (exit {proc.returncode}), meshes: "
          f"{', '.join(per_mesh)}\n")
    print(f"{'mesh':<10} {'method':<27}" + "".join(f"{k:>14}" for k in KEYS))
    for mesh, methods in per_mesh.items():
        for method in METHODS:
            if method in methods:
                values = "".join(f"{_fmt(methods[method].get(k)):>14}" for k in KEYS)
                print(f"{mesh:<10} {method:<27}{values}")
        print(f"{mesh:<10} {'ground truth':<27}{_fmt(truth[mesh]):>14}")
    figure = _opposite_sides(views, Path(args.figure) if args.figure else None)
    print(f"\nopposite-side renders of every mesh: {figure}\n")
    summary = {}
    for method in METHODS:
        rows = [m[method] for m in per_mesh.values() if method in m]
        if rows:
            summary[method] = {k: _mean([r.get(k) for r in rows]) for k in KEYS}
            summary[method]["meshes"] = len(rows)
            print(f"{'mean':<10} {method:<27}" + "".join(
                f"{_fmt(summary[method][k]):>14}" for k in KEYS))
    print(f"{'mean':<10} {'ground truth':<27}{_fmt(_mean(truth.values())):>14}")
    print()
    for line in verdict(per_mesh, summary, truth):
        print(line)
    print(json.dumps({m: {k: s[k] for k in (*CLAIM, "meshes")} for m, s in summary.items()}))


def verdict(per_mesh: dict[str, dict], summary: dict[str, dict],
            truth: dict[str, float | None] | None = None) -> list[str]:
    """The claim, checked: lines saying which targets hold and by how much; `truth` (mesh ->
    the ground truth's own swd, evaluate's truth_swd) adds what a perfect completion scores."""
    lines = []
    baselines = [m for m in summary if m not in ("gloss", *ABLATIONS)]
    for key in CLAIM:
        sign = BETTER[key]
        best = max(baselines, key=lambda m: sign * summary[m][key])
        ours, theirs = summary["gloss"][key], summary[best][key]
        won = sign * (ours - theirs) > 0
        lines.append(f"{key}: gloss {ours:.4f} vs best baseline {best} {theirs:.4f}: "
                     f"{'gloss best' if won else 'gloss not best'} ({ours - theirs:+.4f})")
        perfect = _mean((truth or {}).values())
        if key == "swd" and perfect is not None:
            below = [f"{m} {summary[m][key]:.4f}" for m in summary if summary[m][key] < perfect]
            lines.append(f"swd of the ground truth itself: {perfect:.4f} (mean); below it: "
                         f"{', '.join(below) or 'none'}")
    best = max(baselines, key=lambda m: summary[m]["psnr_unseen"])
    margin = summary["gloss"]["psnr_unseen"] - summary[best]["psnr_unseen"]
    lines.append(f"psnr_unseen margin over the best baseline ({best}): {margin:+.2f} dB "
                 f"(target +1.00)")
    level = sum(m["gloss"]["ssim_unseen"] >= max((m[b]["ssim_unseen"] for b in UV_BASELINES
                                                   if b in m), default=-math.inf)
                for m in per_mesh.values())
    lines.append(f"ssim_unseen not below the best UV-space baseline on {level} of "
                 f"{len(per_mesh)} meshes (target: 3 of 4)")
    for ablation in ABLATIONS:
        for mesh, m in per_mesh.items():
            if ablation in m:
                diffs = {k: m[ablation][k] - m["gloss"][k] for k in ("psnr_unseen", "swd")}
                worse = sum(BETTER[k] * d < 0 for k, d in diffs.items())
                lines.append(f"{ablation} on {mesh}: worse than gloss on {worse} of 2 (psnr_unseen "
                             f"{diffs['psnr_unseen']:+.2f} dB, swd {diffs['swd']:+.3f})")
    return lines


def _opposite_sides(views: Path, path: Path | None) -> Path:
    """Each mesh's evaluate figure of the methods from the opposite side, side by side."""
    from stages.figures import contact_sheet, save_png
    from stages.io.images import read_image

    figures = sorted(views.glob("*/evaluate/report/*opposite_side*.png"))
    images = [read_image(f)[..., :3] for f in figures]
    sheet = contact_sheet(images, [f.parts[-4] for f in figures], cols=len(images), tile=400)
    return save_png(path or views / "opposite_sides.png", sheet)


def _mean(values):
    xs = [v for v in values if isinstance(v, int | float) and math.isfinite(v)]
    return round(sum(xs) / len(xs), 5) if xs else None


def _fmt(value) -> str:
    return "-" if value is None else f"{value:.4f}"


if __name__ == "__main__":
    main()
