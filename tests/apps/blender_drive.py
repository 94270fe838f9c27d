"""Run inside Blender by tests/apps/test_blender_addon.py:

    blender -b --factory-startup --python-exit-code 1 --python blender_drive.py -- SPEC.json

Installs and enables the add-on zip, then, through its operators only: connects, opens a session
of the mesh, makes a reference brush from the reference faces, fills the fill faces with it,
undoes and redoes; loads the view image, sets a rectangle on it, makes a reference from the
view region and fills the region fill faces with it; then sends a UV sphere of its own (an
upload) and fills 20 of its faces. After each step it records the bytes of the image on the
object's material (the packed PNG), and writes them with the session id to the spec's "out"
folder."""

import hashlib
import json
import sys
from pathlib import Path

import bpy

spec = json.loads(Path(sys.argv[sys.argv.index("--") + 1]).read_text())
out = Path(spec["out"])


def select(obj, faces):
    chosen = set(faces)
    for polygon in obj.data.polygons:
        polygon.select = polygon.index in chosen


def material_image(obj):
    """(sha256 of the packed PNG, width, height), or None without an image."""
    image = obj.active_material.node_tree.nodes["gloss_texture"].image
    if image is None:
        return None
    return hashlib.sha256(image.packed_file.data).hexdigest(), *image.size


def check(result):
    if result != {"FINISHED"}:
        raise SystemExit(f"operator returned {result}: {bpy.context.scene.gloss.status}")


bpy.ops.preferences.addon_install(filepath=spec["zip"], overwrite=True)
bpy.ops.preferences.addon_enable(module="gloss_blender")
settings = bpy.context.scene.gloss
settings.server = spec["server"]
check(bpy.ops.gloss.connect())
settings.mesh = spec["mesh"]
settings.params = json.dumps(spec["params"])
check(bpy.ops.gloss.open_session())
obj = bpy.context.active_object
record = {"session": obj["gloss_session"], "faces": len(obj.data.polygons),
          "opened": material_image(obj)}
select(obj, spec["reference_faces"])
check(bpy.ops.gloss.reference(wait=True))
select(obj, spec["fill_faces"])
check(bpy.ops.gloss.fill(wait=True))
record["filled"] = material_image(obj)
record["status"] = settings.status
check(bpy.ops.gloss.undo(wait=True))
record["undone"] = material_image(obj)
check(bpy.ops.gloss.redo(wait=True))
record["redone"] = material_image(obj)
# a reference from the filled faces in the current texture
settings.reference_source, settings.brush_name = "texture", "retexture"
check(bpy.ops.gloss.reference(wait=True))
# a reference from faces as a view chosen in the View list (the session's views) sees them
record["face_view_default"] = settings.view
select(obj, spec["reference_faces"])
settings.reference_source, settings.brush_name, settings.view = "view", "seen", spec["view"]
check(bpy.ops.gloss.reference(wait=True))
# a reference from a rectangle on the view image, and a fill with it
check(bpy.ops.gloss.load_view())
image = bpy.data.images[settings.view_image]
record["view_image"] = {"view": settings.region_view, "size": list(image.size),
                        "sha256": hashlib.sha256(image.packed_file.data).hexdigest()}
check(bpy.ops.gloss.view_rect(**dict(zip(("x0", "y0", "x1", "y1"), spec["rect"], strict=True))))
record["rect"] = list(settings.rect)
settings.brush_name = "boxed"
check(bpy.ops.gloss.region_reference(wait=True))
select(obj, spec["region_fill_faces"])
check(bpy.ops.gloss.fill(wait=True))
record["region_filled"] = material_image(obj)
# an object of one's own: sent (uploaded), its session opened, a fill on it
bpy.ops.mesh.primitive_uv_sphere_add(segments=16, ring_count=8)
mine = bpy.context.active_object
record["sent_faces"] = sum(len(p.vertices) - 2 for p in mine.data.polygons)  # triangles
check(bpy.ops.gloss.send_object())
copy = bpy.context.active_object
record["sent"] = {"session": copy["gloss_session"], "faces": len(copy.data.polygons),
                  "source_hidden": mine.hide_get(), "status": settings.status}
select(copy, range(20))
settings.brush = ""
check(bpy.ops.gloss.fill(wait=True))
record["sent"]["filled"] = material_image(copy)
(out / "record.json").write_text(json.dumps(record))
