"""How far can colour regressed on surface features go? A ceiling for the benchmark's completions.

    python bench/quality.py --store STORE          # first: the benchmark's runs
    python bench/ceiling.py --store STORE [--dag benchmark] [--figure PATH]

For each mesh of a finished benchmark store it scores, on one draw of evaluation cameras
(`stages.metrics.protocol`, seeded by `--seed`, the same draw for every row, so the figures
differ slightly from `evaluate`'s): the mean known colour, `surface_knn`, gloss (the `complete`
texture), and two oracles that regress the unseen texels' colour on surface features fitted on
the *truth* of every mapped texel (the mean colour of the 128 texels of nearest standardised
features), with the features `surface_knn` uses (convexity fine and coarse, occlusion:
`oracle3`) and with up-facing and height added (`oracle5`). No completion that predicts colour
from these features alone, without seeing the unseen texels, can expect to beat its oracle: the
gap between `surface_knn` and `oracle3` is what a better fit of the same features could give,
the gap to `oracle5` what world orientation and height add. Prints a table; the last line is one
JSON object of mesh -> row -> psnr_unseen, ssim_unseen, swd, plus their means.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

ROWS = ("mean_colour", "surface_knn", "gloss", "oracle3", "oracle5")
KEYS = ("psnr_unseen", "ssim_unseen", "swd")


def regress(features: np.ndarray, colours: np.ndarray, source: np.ndarray, target: np.ndarray,
            k: int = 128) -> np.ndarray:
    """(n, 3) mean colour of the k `source` texels nearest each `target` texel in the features
    standardised over the source."""
    from scipy.spatial import cKDTree

    x = features[source]
    mean, spread = x.mean(axis=0), np.maximum(x.std(axis=0), 1e-6)
    _, nearest = cKDTree((x - mean) / spread).query((features[target] - mean) / spread, k=k)
    return colours[source][nearest].mean(axis=1)


def mesh_rows(folder: Path, seed: int) -> dict[str, dict[str, float]]:
    from stages.baselines.surface import SurfaceData
    from stages.baselines.surface_knn import surface_knn_fill
    from stages.geometry.raycast import RayCaster
    from stages.geometry.uvraster import interpolate, rasterize_uv
    from stages.io.artifacts import read_cameras, read_json
    from stages.io.images import read_image
    from stages.io.mesh_artifact import load_prepared
    from stages.metrics import protocol
    from stages.views.features import surface_features

    prepared = load_prepared(folder / "prepare_mesh" / "mesh")
    mesh, size = prepared.mesh, prepared.texture_size
    completed = folder / "complete" / "texture"
    view = read_json(completed / "coverage.json")["view"]
    partial = folder / "backproject" / "partial_textures" / view
    texture = read_image(partial / "texture.png")[..., :3]
    alpha = read_image(partial / "alpha.png", srgb=False)[..., 0]
    truth = read_image(folder / "generate_views" / "ground_truth" / view / "texture.png")[..., :3]
    raster = rasterize_uv(mesh, size)
    mapped, known = raster.mask, alpha > 0.5
    unseen = mapped & ~known
    features = interpolate(raster, surface_features(mesh, np.random.default_rng(seed))
                           .as_matrix())
    textures = {
        "mean_colour": np.where(known[..., None], texture, texture[known & mapped].mean(axis=0)),
        "surface_knn": surface_knn_fill(texture, known, SurfaceData(mesh, raster),
                                        rng=np.random.default_rng(seed)),
        "gloss": read_image(completed / "albedo.png")[..., :3],
    }
    for name, columns in (("oracle3", 3), ("oracle5", 5)):
        out = np.where(known[..., None], texture, 0.0)
        out[unseen] = regress(features[..., :columns], truth, mapped, unseen)
        textures[name] = out
    caster = RayCaster(mesh)
    camera = read_cameras(folder / "sample_cameras" / "cameras.json")[view]
    cams = protocol.evaluation_cameras(mesh, raster, alpha, camera, np.random.default_rng(seed),
                                       100, 256)
    ref = protocol.reference_renders(mesh, caster, cams, texture, alpha, truth)
    textures = {name: textures[name].astype(np.float32) for name in ROWS}
    renders = protocol.method_renders(mesh, caster, cams, textures)
    rows = {}
    for name, tex in textures.items():
        metrics = protocol.evaluate_method(ref, renders[name], tex, mapped, alpha, truth,
                                           np.random.default_rng(seed))
        rows[name] = {k: round(float(metrics[k]), 4) for k in KEYS}
    return rows


def figure(path: Path, results: dict) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    meshes = list(results)
    fig = Figure(figsize=(8, 3.6))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    width = 0.8 / len(ROWS)
    for i, row in enumerate(ROWS):
        ax.bar(np.arange(len(meshes)) + (i - (len(ROWS) - 1) / 2) * width,
               [results[m][row]["psnr_unseen"] for m in meshes], width, label=row)
    ax.set_xticks(np.arange(len(meshes)), meshes)
    values = [results[m][r]["psnr_unseen"] for m in meshes for r in ROWS]
    ax.set_ylim(min(values) - 1.0, max(values) + 2.0)  # room for the legend
    ax.set_ylabel("psnr_unseen (dB)")
    ax.set_title("completions against colour regressed on features fitted on the truth")
    ax.legend(fontsize=8, ncol=len(ROWS), loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--store", required=True, help="a store holding the benchmark's runs")
    ap.add_argument("--dag", default="benchmark", help="the benchmark DAG's name")
    ap.add_argument("--seed", type=int, default=7, help="evaluation cameras and features")
    ap.add_argument("--figure", help="where to write the bar chart (PNG)")
    args = ap.parse_args()
    root = Path(args.store) / "views" / args.dag
    meshes = sorted(p.name for p in root.iterdir() if (p / "complete").is_dir()) \
        if root.is_dir() else []
    if not meshes:
        raise SystemExit(f"{root} holds no completed mesh: run `python bench/quality.py "
                         f"--store {args.store}` first")
    results = {}
    print(f"{'mesh':10} {'row':12} " + " ".join(f"{k:>12}" for k in KEYS))
    for mesh in meshes:
        results[mesh] = mesh_rows(root / mesh, args.seed)
        for row, values in results[mesh].items():
            print(f"{mesh:10} {row:12} " + " ".join(f"{values[k]:12.4f}" for k in KEYS),
                  flush=True)
    results["mean"] = {row: {k: round(float(np.mean([results[m][row][k] for m in meshes])), 4)
                             for k in KEYS} for row in ROWS}
    for row, values in results["mean"].items():
        print(f"{'mean':10} {row:12} " + " ".join(f"{values[k]:12.4f}" for k in KEYS))
    if args.figure:
        figure(Path(args.figure), {m: results[m] for m in meshes})
        print(f"figure: {args.figure}")
    print(json.dumps(results))


if __name__ == "__main__":
    main()
