"""Back-project each de-lit view into a partial texture (R_mat^-1), with per-face sampling
weights for the local cameras of build_patches.

A texel receives a view's albedo when its surface point is visible from the camera (depth test),
not too grazing, away from silhouettes, and the de-lighting was confident there. Face weights
favour faces that are both large and well seen (sqrt(area x confident pixels), normalised).

A view coarser than the texture (one pixel spreads over several texels) leaves a hole of a
pixel's size for each pixel the de-lighting does not trust, and its known texels are dotted.
`close_holes` fills the holes no wider than about one pixel footprint, inside one UV chart
(`stages.geometry.backproject.close_holes`): a texel of such a hole that the view reached with
some confidence (> 0; most are dark specks of albedo the de-lighting trusts too little) keeps
its own value, which is about as close to the truth as the known texels; the others take the
mean of the view's known texels around them. Views as fine as the texture (below 1.5 texels
per pixel) are unchanged.
"""

from __future__ import annotations

from pydantic import Field

from pipeline import Context, Params, stage


class BackprojectParams(Params):
    max_angle_deg: float = Field(70.0, gt=0.0, lt=90.0, description="largest angle between "
                                 "surface normal and view direction, degrees")
    power: float = Field(2.0, ge=0.0, description="weight exponent p in cos^p")
    erode: int = Field(1, ge=0, le=8, description="pixels trimmed at silhouettes and occlusion "
                       "edges")
    min_confidence: float = Field(0.5, ge=0.0, le=1.0, description="de-lighting confidence a "
                                  "pixel needs to be used")
    close_holes: bool = Field(True, description="views coarser than the texture: fill holes no "
                              "wider than about one view pixel (same UV chart) with the view's "
                              "own values there, or the mean of its known texels around them")


@stage(
    inputs={"mesh": "prepare_mesh.mesh", "cameras": "sample_cameras.cameras",
            "delit_views": "delight.delit_views"},
    outputs={"partial_textures": "partial_textures/", "contact_sheet": "contact_sheet.png"},
    params=BackprojectParams,
)
def backproject(ctx: Context[BackprojectParams]) -> None:
    import math

    import numpy as np

    from stages.figures import contact_sheet, save_png
    from stages.geometry.backproject import PartialTexture, chart_labels, close_holes, texel_surface
    from stages.geometry.backproject import backproject as back_project
    from stages.geometry.raycast import RayCaster, render_gbuffer
    from stages.geometry.sampling import face_sampling_weights, visible_pixel_counts
    from stages.geometry.uvraster import rasterize_uv
    from stages.io.artifacts import index_views, read_cameras, write_json
    from stages.io.images import read_image, write_png
    from stages.io.mesh_artifact import load_prepared

    p = ctx.params
    prepared = load_prepared(ctx.inputs["mesh"])
    mesh, size = prepared.mesh, prepared.texture_size
    cameras = read_cameras(ctx.inputs["cameras"])
    delit = ctx.inputs["delit_views"]
    texels = texel_surface(mesh, rasterize_uv(mesh, size))
    charts = chart_labels(texels)
    caster = RayCaster(mesh)
    views = index_views(delit)
    progress = ctx.progress(len(views), "views")
    tiles, labels = [], []
    for view in views:
        # 1. The view's albedo (and materials), with confidence as an extra channel.
        albedo = read_image(delit / view / "albedo.png")[..., :3]
        confidence = read_image(delit / view / "confidence.png", srgb=False)[..., :1]
        channels = [albedo, confidence]
        has_material = (delit / view / "material.png").exists()
        if has_material:
            channels.append(read_image(delit / view / "material.png", srgb=False)[..., :3])
        camera = cameras[view]
        g = render_gbuffer(mesh, camera, caster)
        # 2. Texel-centric back-projection; texels seen with low confidence are dropped.
        part = back_project(texels, camera, g, np.concatenate(channels, axis=-1),
                            max_angle=math.radians(p.max_angle_deg), power=p.power,
                            erode=p.erode)
        alpha = (part.alpha > 0) & (part.texture[..., 3] >= p.min_confidence)
        # 3. Views coarser than the texture: close the holes of a pixel's size.
        if p.close_holes:
            known = PartialTexture(np.where(alpha[..., None], part.texture, 0.0), alpha,
                                   np.where(alpha, part.weight, 0.0), part.footprint)
            # a closed texel the view reached with some confidence keeps its own value
            usable = (part.alpha > 0) & (part.texture[..., 3] > 0)
            trimmed = PartialTexture(part.texture, usable, part.weight, part.footprint)
            part = close_holes(known, texels, charts, trimmed)
            closed = int((part.alpha > 0).sum() - alpha.sum())
            alpha = part.alpha > 0
            ctx.log.info("%s: %.2f texels per pixel, %d texels closed", view, part.footprint,
                         closed)
        texture = np.where(alpha[..., None], part.texture[..., :3], 0.0)
        # 4. Face weights from confident pixels.
        seen = visible_pixel_counts(g.face_id, len(mesh.faces),
                                    known=confidence[..., 0] >= p.min_confidence)
        weights = face_sampling_weights(mesh.face_areas, seen).astype(np.float32)
        out = ctx.outputs["partial_textures"] / view
        out.mkdir()
        write_png(out / "texture.png", texture, bits=16)
        write_png(out / "alpha.png", alpha.astype(np.float32), srgb=False)
        if has_material:
            material = np.where(alpha[..., None], part.texture[..., 4:7], 0.0)
            write_png(out / "material.png", material, bits=16, srgb=False)
        np.save(out / "face_weights.npy", weights)
        tiles += [texture, alpha]
        labels += [f"{view} {alpha.mean():.1%}", "alpha"]
        progress.advance()
    write_json(ctx.outputs["partial_textures"] / "index.json",
               {"views": views, "texture_size": size})
    save_png(ctx.outputs["contact_sheet"], contact_sheet(tiles, labels=labels, cols=6))
