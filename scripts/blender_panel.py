"""A picture of the Blender add-on at work: Blender's window (under Xvfb) with the GLOSS panel,
after the add-on opened a session of a DAG's mesh and filled faces around a point.

    python scripts/blender_panel.py --dag dags/smoke.yaml --store artifacts --mesh urchin \
        --out docs/blender_panel.png

Starts `gloss serve` on a free loopback port, builds the add-on zip, and runs Blender with a
script (below, run inside Blender) that uses the add-on's operators only. Needs Blender and
xvfb-run (Debian: apt install blender xvfb).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

from local_server import gloss_serve  # scripts/local_server.py, beside this file

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

INSIDE = r'''
import json, sys
from pathlib import Path
import bpy

spec = json.loads(Path(sys.argv[sys.argv.index("--") + 1]).read_text())
bpy.context.preferences.view.show_splash = False


def work():
    bpy.ops.preferences.addon_install(filepath=spec["zip"], overwrite=True)
    bpy.ops.preferences.addon_enable(module="gloss_blender")
    for obj in list(bpy.data.objects):  # the start-up cube, camera and light
        bpy.data.objects.remove(obj)
    window = bpy.context.window_manager.windows[0]
    area = next(a for a in window.screen.areas if a.type == "VIEW_3D")
    region = next(r for r in area.regions if r.type == "WINDOW")
    with bpy.context.temp_override(window=window, area=area, region=region):
        s = bpy.context.scene.gloss
        s.server = spec["server"]
        bpy.ops.gloss.connect()
        s.mesh = spec["mesh"]
        bpy.ops.gloss.open_session()
        obj = bpy.context.active_object
        chosen = set(spec["faces"])
        for polygon in obj.data.polygons:
            polygon.select = polygon.index in chosen
        bpy.ops.gloss.fill(wait=True)
        space = area.spaces.active
        space.shading.type = "SOLID"
        space.shading.color_type = "TEXTURE"
        space.show_region_ui = True
        space.overlay.show_floor = False
        bpy.ops.view3d.view_selected()
    bpy.app.timers.register(open_tab, first_interval=1.0)


def open_tab():
    """Click the sidebar's GLOSS tab (Blender 3.4 has no API to choose a tab): the fourth tab
    (Item, Tool, View, GLOSS), about 160 px below the sidebar's top at the default UI scale."""
    window = bpy.context.window_manager.windows[0]
    area = next(a for a in window.screen.areas if a.type == "VIEW_3D")
    ui = next(r for r in area.regions if r.type == "UI")
    x, y = ui.x + ui.width - 10, ui.y + ui.height - 160
    window.event_simulate(type="MOUSEMOVE", value="NOTHING", x=x, y=y)
    window.event_simulate(type="LEFTMOUSE", value="PRESS", x=x, y=y)
    window.event_simulate(type="LEFTMOUSE", value="RELEASE", x=x, y=y)
    window.event_simulate(type="MOUSEMOVE", value="NOTHING", x=x - 600, y=y)
    bpy.app.timers.register(shoot, first_interval=2.0)


def shoot():
    window = bpy.context.window_manager.windows[0]
    with bpy.context.temp_override(window=window):
        bpy.ops.screen.screenshot(filepath=spec["out"])
    bpy.ops.wm.quit_blender()


bpy.app.timers.register(work, first_interval=1.0)
'''


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dag", required=True)
    ap.add_argument("--store", default="artifacts")
    ap.add_argument("--mesh", required=True)
    ap.add_argument("--fraction", type=float, default=0.1, help="faces to fill, nearest a point")
    ap.add_argument("--out", type=Path, default=Path("docs/blender_panel.png"))
    args = ap.parse_args()
    for tool in ("blender", "xvfb-run"):
        if shutil.which(tool) is None:
            raise SystemExit(f"{tool} is not installed: apt install blender xvfb")
    from stages.apps.blender_command import write_addon

    with (gloss_serve(Path(args.dag).resolve(), Path(args.store).resolve()) as base,
          tempfile.TemporaryDirectory() as tmp):
        tmp = Path(tmp)
        write_addon(tmp / "gloss_blender.zip")
        faces = _faces_near_a_point(base, args.mesh, args.fraction)
        spec = {"zip": str(tmp / "gloss_blender.zip"), "server": base, "mesh": args.mesh,
                "faces": faces, "out": str(args.out.resolve())}
        (tmp / "spec.json").write_text(json.dumps(spec))
        (tmp / "inside.py").write_text(INSIDE)
        env = {**os.environ, "HOME": str(tmp), "BLENDER_USER_SCRIPTS": str(tmp / "scripts"),
               "BLENDER_USER_CONFIG": str(tmp / "config")}
        subprocess.run(["xvfb-run", "-a", "-s", "-screen 0 1400x860x24", "blender",
                        "--factory-startup", "--enable-event-simulate", "--python",
                        str(tmp / "inside.py"), "--", str(tmp / "spec.json")],
                       check=True, env=env, timeout=900)
    print(f"wrote {args.out}")


def _faces_near_a_point(base: str, mesh: str, fraction: float) -> list[int]:
    """The `fraction` of the mesh's faces nearest its first vertex facing +Z (the viewer)."""
    import numpy as np

    def call(method, path, body=None):
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(base + path, data=data, method=method,
                                     headers={"Content-Type": "application/json"})
        with urllib.request.urlopen(req, timeout=600) as reply:
            return json.loads(reply.read())

    reply = call("POST", "/api/sessions", {"mesh": mesh})
    sid = reply["session"]["id"]
    while call("GET", f"/api/sessions/{sid}/jobs/{reply['job']}")["state"] in ("queued",
                                                                             "running"):
        time.sleep(0.3)
    data = call("GET", f"/api/sessions/{sid}/mesh.json")
    call("DELETE", f"/api/sessions/{sid}")
    vertices, faces = np.array(data["vertices"]), np.array(data["faces"])
    centres = vertices[faces].mean(axis=1)
    point = centres[np.argmax(centres[:, 2])]
    order = np.argsort(np.linalg.norm(centres - point, axis=1))
    return [int(f) for f in order[: max(1, int(fraction * len(faces)))]]


if __name__ == "__main__":
    main()
