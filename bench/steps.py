"""What more compute buys: psnr_unseen, ssim_unseen and swd of the full model and both ablations
against fine-tuning steps, on the benchmark's urchin (dags/steps.yaml).

    python bench/steps.py [--store artifacts] [--jobs 2] [--figure docs/quality_vs_steps.png]

Each point is a fine-tune from the model's shipped base (250 steps), continued (1000, 3000 and
6000 steps in all, a fresh optimizer at each point), completed from the test view and
evaluated; the baselines are evaluated once and drawn as horizontal lines. About 95 minutes on 2
cores over the benchmark's store (`--store` where bench/quality.py ran: the data is restored).
Prints a table; the last line is one JSON object {model: {steps: {metric: value}}, "baselines":
{method: {metric: value}}}.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from bench.plots import save_figure  # noqa: E402

METRICS = {"psnr_unseen": "PSNR unseen (dB), higher is better",
           "ssim_unseen": "SSIM unseen, higher is better", "swd": "SWD, lower is better"}
MODELS = ("full", "no_geometry", "per_patch")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", default=os.environ.get("GLOSS_STORE", str(REPO / "artifacts")))
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--figure", default=str(REPO / "docs" / "quality_vs_steps.png"))
    args = ap.parse_args()
    start = time.perf_counter()
    dag = REPO / "dags" / "steps.yaml"
    proc = subprocess.run([sys.executable, "-m", "pipeline.cli", "run", str(dag), "--store",
                           args.store, "--jobs", str(args.jobs), "--display", "plain"],
                          env={**os.environ, "PYTHONPATH": str(REPO)})
    print(f"\nsteps run: {time.perf_counter() - start:.0f} s (exit {proc.returncode})\n")
    curves: dict[str, dict[int, dict]] = {m: {} for m in MODELS}
    baselines: dict[str, dict] = {}
    for path in sorted((Path(args.store) / "views" / "steps").glob("*/evaluate_*/metrics.json")):
        match = re.fullmatch(r"evaluate_(\w+)_(\d+)", path.parts[-2])
        methods = json.loads(path.read_text())["methods"]
        curves[match.group(1)][int(match.group(2))] = {k: methods["gloss"][k] for k in METRICS}
        baselines.update({m: {k: v[k] for k in METRICS} for m, v in methods.items()
                          if m != "gloss"})
    print(f"{'model':<14}{'steps':>7}" + "".join(f"{k:>14}" for k in METRICS))
    for model, points in curves.items():
        for steps, values in sorted(points.items()):
            print(f"{model:<14}{steps:>7}" + "".join(f"{values[k]:>14.4f}" for k in METRICS))
    for method, values in baselines.items():
        print(f"{method:<14}{'-':>7}" + "".join(f"{values[k]:>14.4f}" for k in METRICS))
    print(f"\nfigure: {_plot(curves, baselines, Path(args.figure))}")
    print(json.dumps({**{m: {str(s): v for s, v in p.items()} for m, p in curves.items()},
                      "baselines": baselines}))


def _plot(curves: dict, baselines: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(METRICS), figsize=(5 * len(METRICS), 4), dpi=110)
    for ax, (key, title) in zip(axes, METRICS.items(), strict=True):
        for model, points in curves.items():
            steps = sorted(points)
            ax.plot(steps, [points[s][key] for s in steps], marker="o",
                    label=f"gloss ({model.replace('_', ' ')})")
        for i, (method, values) in enumerate(sorted(baselines.items())):
            ax.axhline(values[key], linestyle="--", linewidth=1, color=f"C{i + 3}",
                       label=method)
        ax.set_xscale("log")
        ticks = sorted({s for points in curves.values() for s in points})
        ax.set_xticks(ticks, [str(s) for s in ticks])
        ax.minorticks_off()
        ax.set_xlabel("fine-tuning steps")
        ax.set_title(title)
    axes[0].legend(fontsize=7)
    fig.suptitle("urchin: quality against fine-tuning steps (dashed: baselines)")
    return save_figure(fig, path)


if __name__ == "__main__":
    main()
