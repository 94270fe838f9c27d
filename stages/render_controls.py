"""Render the control images of every global camera: the geometry a view generator follows.

Per camera: camera-frame normals and world positions (float EXR), depth (EXR, 0 off the mesh),
canny edges of the normal and depth renders (OpenCV), the coverage mask, and PNG previews in the
forms ControlNets take (normals as (n + 1) / 2, inverse depth, edges); plus one contact sheet of
all views. These are also what a user feeds an external generator (e.g. ComfyUI) for the
`folder` backend of generate_views.
"""

from __future__ import annotations

from pydantic import Field

from pipeline import Context, Params, stage


class RenderControlsParams(Params):
    canny_low: int = Field(40, ge=0, le=255, description="Canny lower threshold (8-bit units)")
    canny_high: int = Field(120, ge=1, le=255, description="Canny upper threshold")
    supersample: int = Field(1, ge=1, le=5, description="rays per pixel side (odd) for the "
                             "normal and position renders")


@stage(
    inputs={"mesh": "prepare_mesh.mesh", "cameras": "sample_cameras.cameras"},
    outputs={"controls": "controls/", "contact_sheet": "contact_sheet.png"},
    params=RenderControlsParams,
)
def render_controls(ctx: Context[RenderControlsParams]) -> None:
    import numpy as np

    from stages.figures import contact_sheet, save_png
    from stages.geometry.controls import control_images
    from stages.geometry.raycast import RayCaster, render_gbuffer
    from stages.io.artifacts import read_cameras
    from stages.io.images import write_exr, write_png
    from stages.io.mesh_artifact import load_prepared

    mesh = load_prepared(ctx.inputs["mesh"]).mesh
    cameras = read_cameras(ctx.inputs["cameras"])
    caster = RayCaster(mesh)
    progress = ctx.progress(len(cameras), "views")
    tiles = []
    for cam_id, camera in cameras.items():
        # 1. Geometry buffer and the control images derived from it.
        g = render_gbuffer(mesh, camera, caster, supersample=ctx.params.supersample)
        c = control_images(g, ctx.params.canny_low, ctx.params.canny_high)
        # 2. Float buffers as EXR, previews as PNG.
        out = ctx.outputs["controls"] / cam_id
        out.mkdir()
        write_exr(out / "normal.exr", g.normal_cam)
        write_exr(out / "position.exr", g.position)
        write_exr(out / "depth.exr", c.depth)
        write_png(out / "normal.png", c.normal_rgb, srgb=False)
        write_png(out / "depth.png", c.inverse_depth, srgb=False)
        write_png(out / "canny.png", c.canny, srgb=False)
        write_png(out / "mask.png", g.mask.astype(np.float32), srgb=False)
        tiles.append(c.normal_rgb)
        progress.advance()
    # 3. One contact sheet of all normal renders.
    sheet = contact_sheet([(t * 255).astype(np.uint8) for t in tiles], labels=list(cameras))
    save_png(ctx.outputs["contact_sheet"], sheet)
