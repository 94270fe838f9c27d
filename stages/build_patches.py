"""Build the patch dataset: local renders of each training view's partial texture.

For each train and eval view (test views are kept for completion and evaluation), local cameras
are sampled as in the paper — a face by that view's face weights, a point in it, up towards a
random corner, a distance along the normal and a field of view from ranges — and rendered into
patches of albedo, known-alpha, camera-frame normals and positions relative to the centre pixel,
and the surface features of each pixel's point (`conditioning_features`, which a model with
`surface_features` is conditioned on), with the surface prior their holes show in training
(`stages.dataset.view_patches`, which `complete`'s adaptation shares). Written as one
WebDataset shard per view (format: stages/dataset/shards.py and the README), with a contact
sheet.
"""

from __future__ import annotations

from pydantic import Field, model_validator

from pipeline import Context, Params, stage


class BuildPatchesParams(Params):
    patch_size: int = Field(32, ge=16, le=512, description="patch side in pixels (paper: 256; "
                            "the shipped base model: 32)")
    patches_per_view: int = Field(64, ge=1, description="patches kept per view")
    distance: tuple[float, float] = Field((0.15, 0.35), description="camera distance along the "
                                          "normal, unit-cube units (low, high)")
    fov: tuple[float, float] = Field((0.4, 0.8), description="field of view, radians (low, "
                                     "high); the paper's evaluation uses 0.4-0.8")
    min_known: float = Field(0.3, ge=0.0, le=1.0, description="least known fraction of a "
                             "patch's covered pixels")
    reference_size: int = Field(64, ge=8, le=512, description="side of the downsampled "
                                "reference view")
    prior_block: float = Field(0.25, gt=0.0, description="side of the spatial blocks (unit-cube "
                               "units) whose known texels the surface prior of a known texel "
                               "may not use")

    @model_validator(mode="after")
    def _ranges(self) -> BuildPatchesParams:
        for name in ("distance", "fov"):
            low, high = getattr(self, name)
            if not 0 < low <= high:
                raise ValueError(f"{name} must satisfy 0 < low <= high, got {(low, high)}")
        return self


@stage(
    inputs={"mesh": "prepare_mesh.mesh", "partial_textures": "backproject.partial_textures",
            "delit_views": "delight.delit_views", "split": "sample_cameras.split"},
    outputs={"patch_shards": "patch_shards/", "contact_sheet": "contact_sheet.png"},
    params=BuildPatchesParams,
)
def build_patches(ctx: Context[BuildPatchesParams]) -> None:
    import cv2
    import numpy as np

    from stages.baselines.surface import surface_data
    from stages.baselines.surface_knn import texel_features
    from stages.dataset.shards import write_index, write_view_shard
    from stages.dataset.view_patches import PatchSampling, sample_view_patches
    from stages.figures import contact_sheet, save_png
    from stages.geometry.raycast import RayCaster
    from stages.geometry.uvraster import pad_gutters
    from stages.io.artifacts import index_views, read_split
    from stages.io.images import read_image
    from stages.io.mesh_artifact import load_prepared
    from stages.views.features import conditioning_features, surface_features

    p = ctx.params
    prepared = load_prepared(ctx.inputs["mesh"])
    mesh = prepared.mesh
    caster = RayCaster(mesh)
    surface = surface_data(mesh, prepared.texture_size)
    features = texel_features(surface, surface_features(mesh, ctx.rng))
    conditioning = conditioning_features(mesh)
    sampling = PatchSampling(count=p.patches_per_view, patch_size=p.patch_size,
                             distance=p.distance, fov=p.fov, min_known=p.min_known,
                             prior_block=p.prior_block)
    partial, delit = ctx.inputs["partial_textures"], ctx.inputs["delit_views"]
    available = set(index_views(partial))
    split = read_split(ctx.inputs["split"])
    splits, tiles = {}, []
    work = [(s, v) for s in ("train", "eval") for v in split[s] if v in available]
    progress = ctx.progress(len(work), "views")
    for name in ("train", "eval"):
        splits[name] = []
        for view in (v for s, v in work if s == name):
            # 1. The view's partial texture (padded across UV seams), alpha and face weights.
            texture, alpha = pad_gutters(read_image(partial / view / "texture.png")[..., :3],
                                         read_image(partial / view / "alpha.png", srgb=False)[
                                             ..., 0], surface.mapped)
            weights = np.load(partial / view / "face_weights.npy")
            # 2. Local cameras inside the known region, rendered with their surface prior.
            sample = sample_view_patches(mesh, caster, texture, alpha, weights, surface,
                                         features, conditioning, ctx.rng, sampling)
            progress.advance()
            if sample is None:
                ctx.log.warning("%s: no patch reached min_known=%.2f; view skipped", view,
                                p.min_known)
                continue
            stacked = sample.arrays
            # 3. The reference view, downsampled, and the shard.
            view_albedo = read_image(delit / view / "albedo.png")[..., :3]
            reference = cv2.resize(view_albedo, (p.reference_size,) * 2,
                                   interpolation=cv2.INTER_AREA)
            shard = f"{name}/{view}.tar"
            (ctx.outputs["patch_shards"] / name).mkdir(exist_ok=True)
            count = write_view_shard(ctx.outputs["patch_shards"] / shard, view, stacked,
                                     sample.metas, reference)
            splits[name].append({"view": view, "shard": shard, "count": count})
            for i in range(min(4, count)):
                tiles += [stacked["albedo"][i], stacked["known"][i] > 0, stacked["prior"][i],
                          stacked["normals"][i]]
    if not splits["train"]:
        raise RuntimeError("no training patches: check the partial textures and min_known")
    write_index(ctx.outputs["patch_shards"], splits, p.patch_size, p.reference_size)
    save_png(ctx.outputs["contact_sheet"], contact_sheet(tiles, cols=16, tile=96))
    ctx.log.info("%d train and %d eval patches", sum(e["count"] for e in splits["train"]),
                 sum(e["count"] for e in splits["eval"]))
