"""De-light each generated view into albedo (and materials, with a model that predicts them).

Default `sh`: fit low-order (2nd-order spherical-harmonic) shading to the view using its known
camera-frame normals, robustly (so albedo edges do not bias the fit), and divide it out; the
confidence map is low where shading is unreliable (deep shadow, clipped highlights). `onnx`: a
user's intrinsic-decomposition model through onnxruntime (contract: stages/delighting/
onnx_backend.py and the README); roughness and metallic, when the model gives them, are written
as material.png (R metallic, G roughness, B 0), the packing the PBR fill and export use.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from pipeline import Context, ExternalPath, Params, stage


class DelightParams(Params):
    backend: Literal["sh", "onnx"] = Field("sh", description="de-lighting method")
    onnx_model: ExternalPath | None = Field(None, description="onnx: the .onnx model file")
    onnx_encoding: Literal["srgb", "linear"] = Field("srgb", description="onnx: colour "
                                                     "encoding of the model's input and output")


@stage(
    inputs={"views": "generate_views.views", "controls": "render_controls.controls"},
    outputs={"delit_views": "delit_views/", "contact_sheet": "contact_sheet.png"},
    params=DelightParams,
)
def delight(ctx: Context[DelightParams]) -> None:
    import numpy as np

    from stages.figures import contact_sheet, save_png
    from stages.io.artifacts import index_views, write_json
    from stages.io.images import read_image, write_png

    p = ctx.params
    if p.backend == "onnx":
        from stages.delighting.onnx_backend import OnnxDelighter

        if p.onnx_model is None:
            raise ValueError("backend 'onnx' needs onnx_model: the path of a .onnx file")
        method = OnnxDelighter(p.onnx_model, encoding=p.onnx_encoding)
    else:
        from stages.delighting.sh import delight_sh as method
    views, controls = ctx.inputs["views"], ctx.inputs["controls"]
    kept, dropped, tiles, labels = [], {}, [], []
    progress = ctx.progress(len(index_views(views)), "views")
    for view in index_views(views):
        # 1. The lit view with its camera-frame normals and mask.
        image = read_image(views / view / "image.png")[..., :3]
        normals = read_image(controls / view / "normal.exr")
        mask = read_image(controls / view / "mask.png", srgb=False)[..., 0] > 0.5
        # 2. De-light; keep what it gives.
        d = method(image, normals, mask)
        progress.advance()
        if not d.valid:
            dropped[view] = "could not be de-lit (too few usable pixels)"
            continue
        out = ctx.outputs["delit_views"] / view
        out.mkdir()
        write_png(out / "albedo.png", d.albedo, bits=16)
        write_png(out / "confidence.png", d.confidence, srgb=False)
        if d.shading is not None:
            write_png(out / "shading.png", np.clip(d.shading, 0.0, 1.0), srgb=False)
        if d.metallic is not None or d.roughness is not None:
            zero = np.zeros(mask.shape, np.float32)
            material = [zero if m is None else m for m in (d.metallic, d.roughness)] + [zero]
            write_png(out / "material.png", np.stack(material, axis=-1), bits=16, srgb=False)
        kept.append(view)
        tiles += [image, d.albedo, d.confidence]
        labels += [f"{view} lit", "albedo", "confidence"]
    if not kept:
        raise RuntimeError("no view could be de-lit: check the views and their masks")
    write_json(ctx.outputs["delit_views"] / "index.json",
               {"views": kept, "dropped": dropped, "backend": p.backend})
    save_png(ctx.outputs["contact_sheet"], contact_sheet(tiles, labels=labels, cols=6))
