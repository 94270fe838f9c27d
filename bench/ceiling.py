"""How far can a completion from one view go? Oracles to measure the benchmark's completions by.

    python bench/quality.py --store STORE          # first: the benchmark's runs
    python bench/ceiling.py --store STORE [--dag benchmark] [--draws 16] [--figure PATH]

For each mesh of a finished benchmark store it scores, on one draw of evaluation cameras
(`stages.metrics.protocol`, seeded by `--seed`, the same draw for every row, so the figures
differ slightly from `evaluate`'s): the mean known colour, `surface_knn`, `surface_kriging`,
gloss (the `complete` texture), and four oracles:

- `law`: what the procedural generator's own law predicts from the geometry: the test view's
  appearance (palette, weights of the features, contrast, wear, pattern kind: everything but
  the noise tables) baked `--draws` times with other noise tables, averaged. This is the
  expected colour given the geometry and the law: the best any prediction from geometry alone
  can do in squared error on average over draws of the noise.
- `law_kriged`: `law` plus its residual on the known texels of the *truth*, kriged into the
  unseen texels (simple kriging, `stages.baselines.surface_kriging`, with the covariance fitted
  on the truth's residual over every mapped texel: the noise statistics the generator knows).
  The noise is spatially correlated, so the known side says something about the unseen texels
  beside it; this row estimates how much, for a linear predictor that knows the law.
- `oracle3`, `oracle5`: colour regressed on surface features fitted on the truth of *every*
  mapped texel, unseen ones included (the mean colour of the 128 texels of nearest standardised
  features: `surface_knn`'s three, then with up-facing and height). With five features a
  texel's nearest neighbours in feature space are its neighbours on the surface, so these read
  the unseen texels' own noise: they bound nothing, and `law` shows by how much they overstate.

Neither law row is a strict bound. One draw of noise covers the whole mesh, so its realised
statistics (the mean of the mottling over the mesh, how many spots fell) are not the law's
expectation, and a completion that reads them from the known side can beat `law` (the mean
known colour does on the fish). Adding the known residual's mean to `law_kriged` (ordinary
kriging's constant) was worse on the two meshes tried (cylinder -0.16 dB, fish -0.48 dB): the
known side's realised mean is not the unseen side's.

The law rows need the store's views to come from the procedural generator at this code (each
mesh's bake of its test view's appearance must give its ground truth); otherwise they are NaN
and the script says why. Prints a table; the last line is one JSON object of mesh -> row ->
psnr_unseen, ssim_unseen, swd, plus their means.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from bench.plots import save_figure  # noqa: E402

ROWS = ("mean_colour", "surface_knn", "surface_kriging", "gloss", "law", "law_kriged", "oracle3",
        "oracle5")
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


def law_textures(mesh, raster, truth: np.ndarray, known: np.ndarray, prompt: str,
                 views_seed: int, draws: int, rng: np.random.Generator):
    """The `law` and `law_kriged` textures of the module docstring (known texels: the truth's),
    or (None, None, why) when the truth is not the generator's bake of the prompt's
    appearance at this code."""
    from dataclasses import replace

    from stages.baselines.surface_kriging import fit_covariance, krige
    from stages.geometry.uvraster import interpolate
    from stages.views.features import surface_features
    from stages.views.noise import noise_field
    from stages.views.procedural import appearance_from_prompt
    from stages.views.render import bake_appearance

    appearance = appearance_from_prompt(prompt, base_seed=views_seed)
    features = surface_features(mesh, np.random.default_rng(views_seed)).as_matrix()
    mapped = raster.mask
    error = float(np.abs(bake_appearance(mesh, raster, features, appearance) - truth)[mapped]
                  .max())
    if error > 1e-3:
        return None, None, (f"the generator's bake differs from the ground truth by {error:.3f}:"
                            " the views are not the procedural generator's at this code")
    law = np.mean([bake_appearance(mesh, raster, features,
                                   replace(appearance, noise=noise_field(rng)))
                   for _ in range(draws)], axis=0)
    points = interpolate(raster, mesh.vertices)
    residual = (truth - law).astype(np.float64)
    covariance = fit_covariance(points[mapped], residual[mapped], rng)
    source, unseen = known & mapped, mapped & ~known
    kriged = law.copy()
    kriged[unseen] = np.clip(law[unseen] + krige(points[source], residual[source],
                                                 points[unseen], covariance), 0.0, 1.0)
    return law, kriged, None


def mesh_rows(folder: Path, seed: int, views_seed: int, draws: int
              ) -> dict[str, dict[str, float]]:
    from stages.baselines.surface import SurfaceData
    from stages.baselines.surface_knn import surface_knn_fill
    from stages.baselines.surface_kriging import surface_kriging_fill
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
    surface = SurfaceData(mesh, raster)
    textures = {
        "mean_colour": np.where(known[..., None], texture, texture[known & mapped].mean(axis=0)),
        "surface_knn": surface_knn_fill(texture, known, surface, rng=np.random.default_rng(seed)),
        "surface_kriging": surface_kriging_fill(texture, known, surface,
                                                rng=np.random.default_rng(seed)),
        "gloss": read_image(completed / "albedo.png")[..., :3],
    }
    prompt = read_json(folder / "generate_views" / "views" / view / "view.json")["prompt"]
    law, kriged, why = law_textures(mesh, raster, truth, known, prompt, views_seed, draws,
                                    np.random.default_rng(seed))
    if why:
        print(f"{folder.name}: no law rows: {why}", flush=True)
    for name, oracle in (("law", law), ("law_kriged", kriged)):
        if oracle is not None:
            textures[name] = np.where(known[..., None], texture, oracle)
    for name, columns in (("oracle3", 3), ("oracle5", 5)):
        out = np.where(known[..., None], texture, 0.0)
        out[unseen] = regress(features[..., :columns], truth, mapped, unseen)
        textures[name] = out
    caster = RayCaster(mesh)
    camera = read_cameras(folder / "sample_cameras" / "cameras.json")[view]
    cams = protocol.evaluation_cameras(mesh, raster, alpha, camera, np.random.default_rng(seed),
                                       100, 256)
    ref = protocol.reference_renders(mesh, caster, cams, texture, alpha, truth)
    textures = {name: textures[name].astype(np.float32) for name in ROWS if name in textures}
    renders = protocol.method_renders(mesh, caster, cams, textures)
    rows = {name: dict.fromkeys(KEYS, float("nan")) for name in ROWS}
    for name, tex in textures.items():
        metrics = protocol.evaluate_method(ref, renders[name], tex, mapped, alpha, truth,
                                           np.random.default_rng(seed))
        rows[name] = {k: round(float(metrics[k]), 4) for k in KEYS}
    return rows


def figure(path: Path, results: dict) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    meshes = list(results)
    fig = Figure(figsize=(8, 3.6), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    width = 0.8 / len(ROWS)
    for i, row in enumerate(ROWS):
        ax.bar(np.arange(len(meshes)) + (i - (len(ROWS) - 1) / 2) * width,
               [results[m][row]["psnr_unseen"] for m in meshes], width, label=row)
    ax.set_xticks(np.arange(len(meshes)), meshes)
    values = [results[m][r]["psnr_unseen"] for m in meshes for r in ROWS]
    ax.set_ylim(np.nanmin(values) - 1.0, np.nanmax(values) + 2.5)  # room for the legend
    ax.set_ylabel("psnr_unseen (dB)")
    ax.set_title("completions against the generator's law and regressions fitted on the truth")
    ax.legend(fontsize=7, ncol=4, loc="upper left")
    save_figure(fig, path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--store", required=True, help="a store holding the benchmark's runs")
    ap.add_argument("--dag", default="benchmark", help="the benchmark DAG's name")
    ap.add_argument("--seed", type=int, default=7, help="evaluation cameras and features")
    ap.add_argument("--draws", type=int, default=16, help="noise tables `law` averages over")
    ap.add_argument("--figure", help="where to write the bar chart (PNG)")
    args = ap.parse_args()
    root = Path(args.store) / "views" / args.dag
    meshes = sorted(p.name for p in root.iterdir() if (p / "complete").is_dir()) \
        if root.is_dir() else []
    if not meshes:
        raise SystemExit(f"{root} holds no completed mesh: run `python bench/quality.py "
                         f"--store {args.store}` first")
    record = Path(args.store) / "dags" / f"{args.dag}.json"
    dag_file = Path(json.loads(record.read_text())["file"]) if record.is_file() else None
    if dag_file is None or not dag_file.is_file():
        raise SystemExit(f"{record} names no DAG file that exists: the law rows need the DAG's "
                         "seed; re-run `python bench/quality.py` on this store")
    from pipeline.dag import load_dag
    from pipeline.plan import derive_seed

    dag_seed = load_dag(dag_file).seed
    results = {}
    print(f"{'mesh':10} {'row':16} " + " ".join(f"{k:>12}" for k in KEYS))
    for mesh in meshes:
        results[mesh] = mesh_rows(root / mesh, args.seed,
                                  derive_seed(dag_seed, mesh, "generate_views"), args.draws)
        for row, values in results[mesh].items():
            print(f"{mesh:10} {row:16} " + " ".join(f"{values[k]:12.4f}" for k in KEYS),
                  flush=True)
    results["mean"] = {row: {k: round(float(np.mean([results[m][row][k] for m in meshes])), 4)
                             for k in KEYS} for row in ROWS}
    for row, values in results["mean"].items():
        print(f"{'mean':10} {row:16} " + " ".join(f"{values[k]:12.4f}" for k in KEYS))
    if args.figure:
        figure(Path(args.figure), {m: results[m] for m in meshes})
        print(f"figure: {args.figure}")
    print(json.dumps(results))


if __name__ == "__main__":
    main()
