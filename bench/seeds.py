"""Is the per-patch ablation's difference from gloss more than the seed's? Run dags/seeds.yaml
(gloss and the per-patch-attention ablation fine-tuned and completed with seeds 0-3 on the
benchmark's urchin and cylinder, evaluated at the benchmark's cameras) and print each seed's
figures, then per mesh the mean over seeds and the mean paired difference with its standard
error.

    python bench/seeds.py [--store /work/bench_u] [--jobs 2] [--figure PATH]

Give the store where bench/quality.py ran: seed 0 is the benchmark's own run, restored with
everything upstream, and each further seed takes two fine-tunes, two completions and one
evaluation per mesh (seeds 1-3: about 32 minutes per mesh here; a fresh store runs the data
too). The difference is ablation minus gloss, paired by seed (both models of a seed share it): the
paper's ordering wants it negative on psnr_unseen and ssim_unseen and positive on swd. The
figure (default <store>/views/seeds/seeds.png) draws each seed's pair. The last line is one JSON
object {mesh: {"seeds": n, "gloss": {metric: mean}, "per_patch": {...}, "difference": {...},
"standard_error": {...}, "ablation_worse": {metric: seeds where the ablation is worse}}}.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from bench.plots import save_figure  # noqa: E402

METRICS = {"psnr_unseen": 1, "ssim_unseen": 1, "swd": -1}  # +1: higher is better
MODELS = {"gloss": "gloss", "per_patch": "gloss_per_patch_attention"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", default=os.environ.get("GLOSS_STORE", str(REPO / "artifacts")))
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--figure", help="where to write the picture")
    args = ap.parse_args()
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "pipeline.cli", "run",
                           str(REPO / "dags" / "seeds.yaml"), "--store", args.store, "--jobs",
                           str(args.jobs), "--display", "plain"],
                          env={**os.environ, "PYTHONPATH": str(REPO)})
    print(f"\nseeds run: {time.perf_counter() - start:.0f} s (exit {proc.returncode})\n")
    runs = read_runs(Path(args.store) / "views" / "seeds")
    if not runs:
        sys.exit(f"no evaluate_s<seed>/metrics.json under {args.store}/views/seeds: the run "
                 "above failed; see its log")
    summary = {mesh: summarise(seeds) for mesh, seeds in runs.items()}
    print_tables(runs, summary)
    figure = Path(args.figure or Path(args.store) / "views" / "seeds" / "seeds.png")
    print(f"\nfigure: {plot(runs, figure)}")
    print(json.dumps(summary))


def read_runs(views: Path) -> dict[str, dict[int, dict[str, dict[str, float]]]]:
    """{mesh: {seed: {model: {metric: value}}}} from the evaluate reports under `views`."""
    runs: dict[str, dict[int, dict]] = {}
    for path in sorted(views.glob("*/evaluate_s*/metrics.json")):
        seed = int(re.fullmatch(r"evaluate_s(\d+)", path.parent.name).group(1))
        methods = json.loads(path.read_text())["methods"]
        runs.setdefault(path.parent.parent.name, {})[seed] = {
            model: {k: methods[name][k] for k in METRICS} for model, name in MODELS.items()}
    return runs


def summarise(seeds: dict[int, dict[str, dict[str, float]]]) -> dict:
    """Means over seeds, the paired difference (per_patch - gloss), its standard error and the
    count of seeds on which the ablation is worse, per metric."""
    out: dict = {"seeds": len(seeds)}
    for model in MODELS:
        out[model] = {k: statistics.fmean(s[model][k] for s in seeds.values()) for k in METRICS}
    diffs = {k: [s["per_patch"][k] - s["gloss"][k] for s in seeds.values()] for k in METRICS}
    out["difference"] = {k: statistics.fmean(d) for k, d in diffs.items()}
    out["standard_error"] = {k: statistics.stdev(d) / len(d) ** 0.5 if len(d) > 1 else None
                             for k, d in diffs.items()}
    out["ablation_worse"] = {k: sum(sign * x < 0 for x in diffs[k])
                             for k, sign in METRICS.items()}
    return out


def print_tables(runs: dict, summary: dict) -> None:
    head = "".join(f"{m[:4] + ' ' + k:>22}" for m in MODELS for k in METRICS)
    print(f"{'mesh':<10}{'seed':>5}{head}")
    for mesh, seeds in runs.items():
        for seed, models in sorted(seeds.items()):
            print(f"{mesh:<10}{seed:>5}" + "".join(f"{models[m][k]:>22.4f}" for m in MODELS
                                                   for k in METRICS))
    print(f"\n{'mesh':<10}{'metric':<13}{'gloss':>9}{'per_patch':>11}{'difference':>12}"
          f"{'std. error':>12}{'ablation worse':>16}")
    for mesh, s in summary.items():
        for k in METRICS:
            se = s["standard_error"][k]
            print(f"{mesh:<10}{k:<13}{s['gloss'][k]:>9.4f}{s['per_patch'][k]:>11.4f}"
                  f"{s['difference'][k]:>+12.4f}{'-' if se is None else f'{se:.4f}':>12}"
                  f"{s['ablation_worse'][k]:>10} of {s['seeds']}")


def plot(runs: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(runs), len(METRICS), figsize=(4.2 * len(METRICS),
                             3.2 * len(runs)), dpi=110, squeeze=False)
    for row, (mesh, seeds) in zip(axes, runs.items(), strict=True):
        for ax, k in zip(row, METRICS, strict=True):
            order = sorted(seeds)
            for seed in order:
                ax.plot([0, 1], [seeds[seed][m][k] for m in MODELS], color="0.6", linewidth=1)
            for i, model in enumerate(MODELS):
                ax.scatter([i] * len(order), [seeds[s][model][k] for s in order],
                           color=f"C{i}", zorder=3)
            ax.set_xticks([0, 1], ["gloss", "per-patch ablation"])
            ax.set_xlim(-0.4, 1.4)
            ax.set_title(f"{mesh}: {k} ({'higher' if METRICS[k] > 0 else 'lower'} is better)",
                         fontsize=9)
    fig.suptitle("gloss and the per-patch-attention ablation, one line per seed")
    return save_figure(fig, path)


if __name__ == "__main__":
    main()
