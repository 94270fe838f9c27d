"""Evaluate a test view's completion against simpler ways to fill the texture.

On the same test view (its partial texture is what every method starts from): the completion of
`complete`, the model ablations when the DAG has them as stage instances
(`complete_no_geometry`, `complete_per_patch`), and the baselines of `stages.baselines.registry`
computed here: UV-space OpenCV Telea, FSR_FAST and nearest known texel, the mean known colour,
geometry_nn (each unseen patch copies the known patch of nearest local geometry; its cameras are
seeded from the run's seed), surface_knn (each unseen texel takes the mean colour of the known
texels of nearest curvature and occlusion) and surface_kriging (surface_knn plus what it leaves
unexplained on the known texels, kriged into the unseen texels beside them). Metrics
(stages/metrics/protocol.py):
patch-distribution distance over unseen regions (swd; swd_gt against ground truth;
truth_swd, the ground truth's own swd: what a perfect completion scores), SSIM/PSNR
over unseen texels and from the side opposite the test view, and the error on the known region;
LPIPS, FID, CMMD and DreamSim when their ONNX networks are given. Output: metrics.json and an
HTML report that opens with a one-line verdict (on how many metrics gloss is best, and which
method is best most often; stages/metrics/ranking.py), then the reference view, each method from
the opposite side, texture maps, the metrics table (the best of each column in bold, an arrow
for the better direction) and plots, and a lit turntable of the result.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from pipeline import Context, ExternalPath, Input, Params, stage

BaselineName = Literal["telea", "fsr", "nearest", "mean_colour", "geometry_nn", "surface_knn",
                       "surface_kriging"]
BASELINES: tuple[BaselineName, ...] = ("telea", "fsr", "nearest", "mean_colour", "geometry_nn",
                                       "surface_knn", "surface_kriging")
TABLE_METRICS = ("swd", "swd_gt", "ssim_unseen", "psnr_unseen", "ssim_opposite",
                 "psnr_opposite", "known_error")


class EvaluateParams(Params):
    baselines: tuple[BaselineName, ...] = Field(
        BASELINES, description="baselines computed on the same view (stages.baselines.registry): "
        "UV-space Telea, FSR, nearest texel; mean known colour; geometry-matched patch copy; "
        "mean of the known texels of nearest curvature and occlusion; the same plus its "
        "residual on the known texels kriged into the unseen ones")
    patches: int = Field(100, ge=4, description="patch cameras per region (paper: ~100)")
    patch_resolution: int = Field(256, ge=32, le=1024, description="patch side (paper: 256)")
    fsr_max_size: int = Field(512, ge=64, le=2048, description="FSR runs at most at this size")
    ground_truth: Literal["auto", "views", "mesh", "none"] = Field(
        "auto", description="ground truth: the test view's generated texture (views), the "
        "mesh's own texture (mesh), or auto (views, else mesh)")
    turntable_frames: int = Field(24, ge=1, le=120, description="frames of the lit turntable")
    lpips_onnx: ExternalPath | None = Field(None, description="LPIPS network (ONNX, contract "
                                            "in stages/metrics/networks.py)")
    fid_onnx: ExternalPath | None = Field(None, description="FID feature extractor (ONNX)")
    cmmd_onnx: ExternalPath | None = Field(None, description="CMMD image embedder (ONNX)")
    dreamsim_onnx: ExternalPath | None = Field(None, description="DreamSim network (ONNX)")


@stage(
    inputs={"mesh": "prepare_mesh.mesh", "cameras": "sample_cameras.cameras",
            "split": "sample_cameras.split", "views": "generate_views.views",
            "ground_truth": "generate_views.ground_truth",
            "partial_textures": "backproject.partial_textures", "completion": "complete.texture",
            "no_geometry": Input("complete_no_geometry.texture", optional=True),
            "per_patch": Input("complete_per_patch.texture", optional=True)},
    outputs={"metrics": "metrics.json", "report": "report/"},
    params=EvaluateParams,
)
def evaluate(ctx: Context[EvaluateParams]) -> None:
    from concurrent.futures import ThreadPoolExecutor

    import numpy as np

    from stages.baselines.registry import BASELINES as METHODS
    from stages.baselines.surface import SurfaceData
    from stages.geometry.raycast import RayCaster
    from stages.geometry.uvraster import rasterize_uv
    from stages.io.artifacts import read_cameras, read_json, read_split, write_json
    from stages.io.images import read_image
    from stages.io.mesh_artifact import load_prepared
    from stages.metrics import protocol

    p = ctx.params
    prepared = load_prepared(ctx.inputs["mesh"])
    mesh, size = prepared.mesh, prepared.texture_size
    completion = ctx.inputs["completion"]
    coverage = read_json(completion / "coverage.json")
    view = coverage.get("view") or read_split(ctx.inputs["split"])["test"][0]
    camera = read_cameras(ctx.inputs["cameras"])[view]
    # 1. What every method starts from, and the truth when known.
    partial = ctx.inputs["partial_textures"] / view
    texture = read_image(partial / "texture.png")[..., :3]
    alpha = read_image(partial / "alpha.png", srgb=False)[..., 0]
    truth, truth_source = _ground_truth(p.ground_truth, ctx.inputs["ground_truth"] / view,
                                        prepared, size)
    raster = rasterize_uv(mesh, size)
    mapped = raster.mask
    caster = RayCaster(mesh)
    # 2. The methods' textures.
    textures = {"gloss": read_image(completion / "albedo.png")[..., :3]}
    for name, method in (("no_geometry", "gloss_no_geometry"),
                         ("per_patch", "gloss_per_patch_attention")):
        if ctx.inputs[name] is not None:
            textures[method] = read_image(ctx.inputs[name] / "albedo.png")[..., :3]
    known = alpha > 0.5
    surface = SurfaceData(mesh, raster)
    options = {"fsr": {"max_size": p.fsr_max_size},
               "geometry_nn": {"rng": np.random.default_rng(ctx.seed), "caster": caster},
               "surface_knn": {"rng": np.random.default_rng(ctx.seed)},
               "surface_kriging": {"rng": np.random.default_rng(ctx.seed)}}
    with ThreadPoolExecutor(1) as beside:  # FSR holds one core for seconds, without the GIL
        fsr = (beside.submit(METHODS["fsr"], texture, known, surface, **options["fsr"])
               if "fsr" in p.baselines else None)
        fills = {name: METHODS[name](texture, known, surface, **options.get(name, {}))
                 for name in p.baselines if name != "fsr"}
        # 3. Cameras and reference renders, then each method's metrics on the same cameras.
        cams = protocol.evaluation_cameras(mesh, raster, alpha, camera, ctx.rng, p.patches,
                                           p.patch_resolution)
        ref = protocol.reference_renders(mesh, caster, cams, texture, alpha, truth)
        if fsr is not None:
            fills["fsr"] = fsr.result()
    textures.update({name: fills[name].astype(np.float32) for name in p.baselines})
    renders = protocol.method_renders(mesh, caster, cams, textures)
    metrics = {}
    progress = ctx.progress(len(textures), "methods")
    for name, tex in textures.items():
        metrics[name] = protocol.evaluate_method(ref, renders[name], tex, mapped, alpha, truth,
                                                 np.random.default_rng(ctx.seed))
        metrics[name].update(_networks(p, renders[name], ref))
        progress.advance()
    result = {"view": view, "ground_truth": truth_source, "texture_size": size,
              "truth_swd": protocol.truth_swd(ref, np.random.default_rng(ctx.seed)),
              "unseen_cameras": len(cams.unseen), "known_cameras": len(cams.known),
              "known_fraction": float(known[mapped].mean()), "completion": coverage,
              "methods": metrics}
    write_json(ctx.outputs["metrics"], _finite(result))
    # 4. The report.
    _report(ctx.outputs["report"], result, textures, renders, ref, mesh, ctx.inputs["views"],
            view, texture, alpha, truth, p.turntable_frames, cams.opposite)


def _ground_truth(choice, view_folder, prepared, size):
    import cv2

    from stages.io.images import read_image

    if choice in ("auto", "views") and (view_folder / "texture.png").is_file():
        return read_image(view_folder / "texture.png")[..., :3], "views"
    if choice in ("auto", "mesh") and prepared.texture is not None:
        tex = prepared.texture
        if tex.shape[:2] != (size, size):
            tex = cv2.resize(tex, (size, size), interpolation=cv2.INTER_AREA)
        return tex, "mesh"
    if choice in ("views", "mesh"):
        raise ValueError(f"ground_truth={choice!r} but none is available: the {choice} have no "
                         "texture; use auto or none")
    return None, "none"


def _networks(p, renders, ref) -> dict:
    from stages.metrics import networks

    out = {}
    if renders.known is not None:
        out["lpips"] = networks.lpips(p.lpips_onnx, renders.known, ref.known_patches,
                                      ref.known_mask).as_dict()
    if renders.unseen is not None:
        out["fid"] = networks.fid(p.fid_onnx, renders.unseen, ref.known_patches).as_dict()
        out["cmmd"] = networks.cmmd(p.cmmd_onnx, renders.unseen, ref.known_patches).as_dict()
    if ref.opposite_truth is not None:
        out["dreamsim"] = networks.dreamsim(p.dreamsim_onnx, renders.opposite[None],
                                            ref.opposite_truth[None]).as_dict()
    return out


def _finite(value):
    """JSON has no NaN or infinity: NaN -> null, inf -> "inf"."""
    import math

    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, float):
        return None if math.isnan(value) else ("inf" if math.isinf(value) else value)
    return value


def _report(folder, result, textures, renders, ref, mesh, views, view, partial, alpha, truth,
            frames, opposite):
    import math

    import numpy as np

    from stages.figures import HtmlReport, bar_chart, contact_sheet, save_gif, save_mp4
    from stages.geometry.lit import LitRenderer, orbit_cameras
    from stages.io.images import read_image
    from stages.metrics.ranking import BETTER, best_methods, verdict

    methods = result["methods"]
    r = HtmlReport(f"Evaluation of view {view}")
    r.text(verdict(methods, BETTER))
    r.text(f"Ground truth: {result['ground_truth']}. Known texels: "
           f"{result['known_fraction']:.1%} of the mapped texture. Patch cameras: "
           f"{result['unseen_cameras']} over unseen faces, {result['known_cameras']} over known "
           "faces. In the table the best of each column is in bold; an arrow says whether "
           "higher or lower is better.")
    if math.isfinite(result["truth_swd"]):
        r.text(f"The ground truth itself scores swd {result['truth_swd']:.4f}: what a perfect "
               "completion would score. A method below it copies the known region's patches "
               "more closely than the true texture of the unseen region resembles them.")
    r.heading("Reference view")
    lit = read_image(views / view / "image.png")[..., :3]
    r.image(contact_sheet([lit, partial, alpha > 0.5], ["test view", "partial texture",
                                                        "known texels"], tile=256),
            "the view every method starts from")
    r.heading("Metrics")
    names = list(methods)
    best = best_methods(methods, {k: BETTER[k] for k in TABLE_METRICS})
    rows = [[name, *[m.get(k) for k in TABLE_METRICS]] for name, m in methods.items()]
    bold = {(names.index(name), 1 + c) for c, k in enumerate(TABLE_METRICS)
            for name in best.get(k, [])}
    r.table(rows, ["method", *[f"{k} {'↑' if BETTER[k] > 0 else '↓'}" for k in TABLE_METRICS]],
            bold=bold)
    bar_chart(folder / "metrics.png", methods, [k for k in TABLE_METRICS if any(
        np.isfinite(m.get(k, np.nan)) for m in methods.values())])
    r.image(folder / "metrics.png", "metrics per method")
    r.heading("From the side opposite the test view")
    tiles = [renders[n].opposite for n in textures]
    labels = list(textures)
    if ref.opposite_truth is not None:
        tiles.append(ref.opposite_truth)
        labels.append("ground truth")
    r.image(contact_sheet(tiles, labels, tile=256), "opposite-side renders of the albedo (what "
            "ssim_opposite and psnr_opposite compare; ray cast, unlit)")
    shown = {**textures, **({"ground truth": truth} if truth is not None else {})}
    # One GL context for every lit picture: gloss's turntable, then each texture in turn.
    with LitRenderer(mesh, textures["gloss"]) as renderer:
        spin = [renderer.render(c)[0] for c in orbit_cameras(frames)]
        lit = []
        for tex in shown.values():
            renderer.set_texture(tex)
            lit.append(renderer.render(opposite)[0])
    r.image(contact_sheet(lit, list(shown), tile=256), "the same side lit (pyrender)")
    r.heading("Texture maps")
    tiles = [partial, *textures.values()] + ([truth] if truth is not None else [])
    labels = ["partial", *textures] + (["ground truth"] if truth is not None else [])
    r.image(contact_sheet(tiles, labels, tile=256), "textures in UV space")
    r.heading("Turntable of the completed texture")
    save_gif(folder / "turntable.gif", spin)
    save_mp4(folder / "turntable.mp4", spin)
    r.image(folder / "turntable.mp4", "turntable (gloss), lit by pyrender; also turntable.gif")
    r.write(folder)
