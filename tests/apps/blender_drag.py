"""Run inside Blender with a window (under Xvfb) by tests/apps/test_blender_addon.py:

    xvfb-run -a blender --factory-startup --enable-event-simulate --python blender_drag.py \
        -- SPEC.json

Installs and enables the add-on zip, turns the 3D View into an Image Editor showing a 192 x 128
image as the loaded view image, starts the add-on's Drag rectangle operator as its button
does, and drags the mouse (simulated events at the window positions of image pixels (60, 50)
and (130, 120), through view2d) with the rectangle drawn meanwhile; writes the settings'
rectangle and status to the spec's "out" folder and quits."""

import json
import sys
from pathlib import Path

import bpy

spec = json.loads(Path(sys.argv[sys.argv.index("--") + 1]).read_text())
bpy.context.preferences.view.show_splash = False
WIDTH, HEIGHT = 192, 128


def image_editor():
    window = bpy.context.window_manager.windows[0]
    area = next(a for a in window.screen.areas if a.type == "IMAGE_EDITOR")
    return window, area, next(r for r in area.regions if r.type == "WINDOW")


def window_xy(region, x, y):
    """Window coordinates of the point (x, y) in pixels of the image (y down)."""
    rx, ry = region.view2d.view_to_region(x / WIDTH, 1 - y / HEIGHT, clip=False)
    return region.x + rx, region.y + ry


def setup():
    bpy.ops.preferences.addon_install(filepath=spec["zip"], overwrite=True)
    bpy.ops.preferences.addon_enable(module="gloss_blender")
    window = bpy.context.window_manager.windows[0]
    area = next(a for a in window.screen.areas if a.type == "VIEW_3D")
    area.type = "IMAGE_EDITOR"
    image = bpy.data.images.new("gloss_view_test", WIDTH, HEIGHT)
    area.spaces.active.image = image
    bpy.context.scene.gloss.view_image = image.name
    bpy.app.timers.register(drag, first_interval=0.5)


def drag():
    window, area, region = image_editor()
    with bpy.context.temp_override(window=window, area=area, region=region):
        bpy.ops.gloss.view_rect("INVOKE_DEFAULT")
    x, y = window_xy(region, 60, 50)
    window.event_simulate(type="MOUSEMOVE", value="NOTHING", x=x, y=y)
    window.event_simulate(type="LEFTMOUSE", value="PRESS", x=x, y=y)
    for t in (0.25, 0.5, 0.75, 1.0):
        x, y = window_xy(region, 60 + 70 * t, 50 + 70 * t)
        window.event_simulate(type="MOUSEMOVE", value="NOTHING", x=x, y=y)
    window.event_simulate(type="LEFTMOUSE", value="RELEASE", x=x, y=y)
    bpy.app.timers.register(finish, first_interval=0.5)


def finish():
    s = bpy.context.scene.gloss
    (Path(spec["out"]) / "drag.json").write_text(json.dumps({"rect": list(s.rect),
                                                             "status": s.status}))
    bpy.ops.wm.quit_blender()


bpy.app.timers.register(setup, first_interval=1.0)
