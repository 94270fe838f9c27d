"""GLOSS texturing in Blender: a panel (3D View > sidebar > GLOSS) that talks to `gloss serve`.

Connect to the server, open a session of one of its DAG's meshes or send the active object
(uploaded; the mesh comes back in as an object whose faces are the server's face indices),
select faces in Edit Mode, optionally make a reference brush from selected faces the test view
sees, and fill the selection: progress shows
in the panel, and the returned texture goes on the object's material. Undo and redo step
through the session's history, which lives in the server's store.

Built by `gloss blender-addon --out gloss_blender.zip`; install it with Edit > Preferences >
Add-ons > Install. Blender 3.4 or newer.
"""

import json
import math
import os
import tempfile

import bpy

from .client import Client, ServerError, progress_text

bl_info = {
    "name": "GLOSS texturing",
    "author": "gloss-pipeline",
    "version": (0, 1, 0),
    "blender": (3, 4, 0),
    "location": "View3D > Sidebar > GLOSS",
    "description": "Fill selected faces with geometry-aware texture from a gloss serve server",
    "category": "Material",
}

TEXTURE_NODE = "gloss_texture"
_MESHES: list[str] = []  # the connected server's mesh ids (the enum's items)


# --- scene state --------------------------------------------------------------------------
def _mesh_items(self, context):
    return [(m, m, f"mesh {m} of the server's DAG") for m in _MESHES] or [
        ("", "(connect first)", "")
    ]


class GlossSettings(bpy.types.PropertyGroup):
    server: bpy.props.StringProperty(name="Server", default="http://127.0.0.1:8765",
                                     description="address gloss serve printed")
    token: bpy.props.StringProperty(name="Token", subtype="PASSWORD", default="",
                                    description="token gloss serve printed (off loopback)")
    mesh: bpy.props.EnumProperty(name="Mesh", items=_mesh_items,
                                 description="mesh of the server's DAG")
    brush: bpy.props.StringProperty(name="Brush", default="",
                                    description="session brush to fill with (empty: the DAG's)")
    brush_name: bpy.props.StringProperty(name="Name", default="reference",
                                         description="name of the brush to make")
    view: bpy.props.StringProperty(name="View", default="",
                                   description="view the reference faces are seen in (empty: "
                                   "the DAG's brush view)")
    reference_source: bpy.props.EnumProperty(
        name="From", default="view",
        items=[("view", "View", "the selected faces as the view sees them"),
               ("texture", "Texture", "the selected faces in the session's current texture")])
    params: bpy.props.StringProperty(name="Parameters", default="{}",
                                     description='other fill parameters as JSON, e.g. '
                                     '{"steps": 10} (the fill stage\'s)')
    job: bpy.props.StringProperty(default="")
    status: bpy.props.StringProperty(name="Status", default="not connected")
    progress: bpy.props.FloatProperty(name="Progress", subtype="PERCENTAGE", min=0, max=100)


def _settings(context) -> GlossSettings:
    return context.scene.gloss


def _client(context) -> Client:
    s = _settings(context)
    return Client(s.server, s.token)


def _session_object(context):
    """The active object, which must be a session's mesh."""
    obj = context.active_object
    if obj is None or obj.type != "MESH" or not obj.get("gloss_session"):
        raise ServerError("select the object a GLOSS session imported (Open session)")
    return obj


def selected_faces(obj) -> list[int]:
    """Indices of the object's selected faces (Edit Mode selection included)."""
    if obj.mode == "EDIT":
        obj.update_from_editmode()
    return [p.index for p in obj.data.polygons if p.select]


# --- mesh and texture ---------------------------------------------------------------------
def build_object(context, name: str, data: dict):
    """A mesh object from the server's working mesh, face i = the server's face i, with its UVs;
    Y-up to Blender's Z-up by the object's rotation (the data keep the server's frame)."""
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata(data["vertices"], [], data["faces"])
    layer = mesh.uv_layers.new(name="UVMap")
    corners = [0] * len(mesh.loops)
    mesh.loops.foreach_get("vertex_index", corners)
    uv = data["uv"]
    layer.data.foreach_set("uv", [c for v in corners for c in uv[v]])
    mesh.update()
    obj = bpy.data.objects.new(name, mesh)
    obj.rotation_euler = (math.pi / 2, 0.0, 0.0)
    context.collection.objects.link(obj)
    material = bpy.data.materials.new(f"{name}_gloss")
    material.use_nodes = True
    nodes = material.node_tree.nodes
    node = nodes.new("ShaderNodeTexImage")
    node.name = TEXTURE_NODE
    bsdf = next(n for n in nodes if n.type == "BSDF_PRINCIPLED")
    material.node_tree.links.new(node.outputs["Color"], bsdf.inputs["Base Color"])
    mesh.materials.append(material)
    return obj


def apply_texture(obj, png: bytes):
    """Put the PNG on the object's GLOSS image node, packed into the .blend."""
    node = obj.active_material.node_tree.nodes[TEXTURE_NODE]
    name = f"{obj.name}_albedo"
    fd, path = tempfile.mkstemp(suffix=".png", prefix="gloss_")
    with os.fdopen(fd, "wb") as f:
        f.write(png)
    try:
        old = bpy.data.images.get(name)
        image = bpy.data.images.load(path, check_existing=False)
        image.colorspace_settings.name = "sRGB"
        image.pack()
        if old is not None:
            old.user_remap(image)
            bpy.data.images.remove(old)
        image.name = name
        node.image = image
    finally:
        os.remove(path)
    return image


def _refresh_texture(context, obj) -> None:
    """The session's current texture on the object; none before the first fill (or after
    undoing it)."""
    png = _client(context).texture(obj["gloss_session"])
    if png is None:
        obj.active_material.node_tree.nodes[TEXTURE_NODE].image = None
    else:
        apply_texture(obj, png)


def _fill_params(text: str) -> dict:
    try:
        params = json.loads(text or "{}")
    except ValueError as exc:
        raise ServerError(f"Parameters is not JSON ({exc}): write e.g. {{\"steps\": 10}}") from None
    if not isinstance(params, dict):
        raise ServerError('Parameters must be a JSON object, e.g. {"steps": 10}')
    return params


# --- operators ----------------------------------------------------------------------------
class _Operator(bpy.types.Operator):
    """Server errors become a report naming what to do, never a traceback."""

    def execute(self, context):
        try:
            return self.run(context)
        except ServerError as exc:
            _settings(context).status = str(exc)
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}


class GLOSS_OT_connect(_Operator):
    bl_idname = "gloss.connect"
    bl_label = "Connect"
    bl_description = "Connect to gloss serve and list its DAG's meshes"

    def run(self, context):
        _MESHES[:] = _client(context).meshes()
        s = _settings(context)
        if _MESHES:
            s.mesh = _MESHES[0]
        s.status = f"connected: {len(_MESHES)} meshes"
        return {"FINISHED"}


class GLOSS_OT_open(_Operator):
    bl_idname = "gloss.open_session"
    bl_label = "Open session"
    bl_description = "Open a session of the mesh and import it with its current texture"

    def run(self, context):
        s = _settings(context)
        if not s.mesh:
            raise ServerError("connect first, then choose a mesh")
        client = _client(context)
        sid = client.open_session(s.mesh)
        obj = build_object(context, f"gloss_{s.mesh}", client.mesh(sid))
        obj["gloss_session"] = sid
        _refresh_texture(context, obj)
        context.view_layer.objects.active = obj
        obj.select_set(True)
        s.status = f"session {sid[:8]} of {s.mesh}"
        return {"FINISHED"}


class GLOSS_OT_send(_Operator):
    bl_idname = "gloss.send_object"
    bl_label = "Send active object"
    bl_description = ("Upload the active mesh object (triangulated, with its UVs) and open a "
                      "session of it: the server runs its DAG's stages on it")

    def run(self, context):
        source = context.active_object
        if source is None or source.type != "MESH":
            raise ServerError("select a mesh object to send")
        if source.get("gloss_session"):
            raise ServerError("this object came from a session already: fill it directly")
        path = os.path.join(tempfile.mkdtemp(prefix="gloss_"), f"{_file_name(source.name)}.obj")
        try:
            bpy.ops.object.select_all(action="DESELECT")
            source.select_set(True)
            bpy.ops.wm.obj_export(filepath=path, export_selected_objects=True, export_uv=True,
                                  export_normals=False, export_materials=False,
                                  export_triangulated_mesh=True, forward_axis="NEGATIVE_Z",
                                  up_axis="Y")
            with open(path, "rb") as f:
                data = f.read()
        finally:
            if os.path.exists(path):
                os.remove(path)
            os.rmdir(os.path.dirname(path))
        s = _settings(context)
        client = _client(context)
        upload = client.upload(os.path.basename(path), data)
        s.status = f"sent {upload['faces']} faces; opening a session (the DAG's stages run)"
        sid = client.open_session(upload=upload["upload"])
        obj = build_object(context, f"gloss_{source.name}", client.mesh(sid))
        obj["gloss_session"] = sid
        obj.location = source.matrix_world.translation  # the server's copy is unit-sized
        _refresh_texture(context, obj)
        source.hide_set(True)
        context.view_layer.objects.active = obj
        obj.select_set(True)
        s.status = f"session {sid[:8]} of {source.name}"
        return {"FINISHED"}


def _file_name(name: str) -> str:
    """A file name the server accepts (letters, digits, '_', '-', '.')."""
    kept = "".join(c if c.isalnum() or c in "_-" else "_" for c in name).strip("_-")
    return kept[:60] or "object"


class _JobOperator(_Operator):
    """Start a job, then follow it: modal with a timer in the UI, blocking with `wait` (and in
    background mode); on success the object's texture is refreshed."""

    wait: bpy.props.BoolProperty(default=False, options={"SKIP_SAVE"},
                                 description="block until the job ends")

    def start(self, context, client: Client, sid: str) -> str:
        raise NotImplementedError

    def run(self, context):
        obj = _session_object(context)
        client = _client(context)
        self._object, self._sid = obj.name, obj["gloss_session"]
        self._job = self.start(context, client, self._sid)
        s = _settings(context)
        s.job, s.progress = self._job, 0.0
        if self.wait or bpy.app.background:
            state = client.wait(self._sid, self._job, lambda st: self._show(context, st))
            return self._finish(context, state)
        self._timer = context.window_manager.event_timer_add(0.25, window=context.window)
        context.window_manager.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        try:
            state = _client(context).job(self._sid, self._job)
            self._show(context, state)
            if state["state"] in ("queued", "running"):
                return {"PASS_THROUGH"}
            if state["state"] != "done":
                raise ServerError(f"{state['kind']} {state['state']}: {state.get('error')}")
            return self._finish(context, state)
        except ServerError as exc:
            _settings(context).status = str(exc)
            self.report({"ERROR"}, str(exc))
            self._stop(context)
            return {"CANCELLED"}

    def _show(self, context, state: dict) -> None:
        s = _settings(context)
        s.status = progress_text(state)
        progress = state.get("progress") or {}
        if progress.get("total"):
            s.progress = 100.0 * progress.get("done", 0) / progress["total"]
        for area in context.screen.areas if context.screen else ():
            area.tag_redraw()

    def _finish(self, context, state: dict):
        self._stop(context)
        obj = bpy.data.objects[self._object]
        _refresh_texture(context, obj)
        s = _settings(context)
        s.status, s.progress, s.job = f"{state['kind']} done", 100.0, ""
        return {"FINISHED"}

    def _stop(self, context) -> None:
        if getattr(self, "_timer", None) is not None:
            context.window_manager.event_timer_remove(self._timer)
            self._timer = None


class GLOSS_OT_fill(_JobOperator):
    bl_idname = "gloss.fill"
    bl_label = "Fill selection"
    bl_description = "Fill the selected faces with the brush and put the texture on the object"

    def start(self, context, client, sid):
        faces = selected_faces(_session_object(context))
        if not faces:
            raise ServerError("no face selected: select faces in Edit Mode first")
        s = _settings(context)
        return client.fill(sid, faces, s.brush or None, _fill_params(s.params))


class GLOSS_OT_reference(_JobOperator):
    bl_idname = "gloss.reference"
    bl_label = "Make reference"
    bl_description = ("Make a brush from the selected faces, as the view sees them or in the "
                      "current texture; the next fills use it")

    def start(self, context, client, sid):
        s = _settings(context)
        faces = selected_faces(_session_object(context))
        if not faces:
            raise ServerError("no face selected: select the reference faces in Edit Mode")
        job = client.brush(sid, s.brush_name, faces, s.view or None, s.reference_source)
        s.brush = s.brush_name
        return job


class GLOSS_OT_undo(_JobOperator):
    bl_idname = "gloss.undo"
    bl_label = "Undo"

    def start(self, context, client, sid):
        return client.step(sid, "undo")


class GLOSS_OT_redo(_JobOperator):
    bl_idname = "gloss.redo"
    bl_label = "Redo"

    def start(self, context, client, sid):
        return client.step(sid, "redo")


class GLOSS_OT_cancel(_Operator):
    bl_idname = "gloss.cancel"
    bl_label = "Cancel"

    def run(self, context):
        obj = _session_object(context)
        _client(context).cancel(obj["gloss_session"])
        _settings(context).status = "cancelling"
        return {"FINISHED"}


# --- the panel ----------------------------------------------------------------------------
class GLOSS_PT_panel(bpy.types.Panel):
    bl_label = "GLOSS texturing"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "GLOSS"

    def draw(self, context):
        s = _settings(context)
        layout = self.layout
        col = layout.column(align=True)
        col.prop(s, "server")
        col.prop(s, "token")
        col.operator("gloss.connect")
        col = layout.column(align=True)
        col.prop(s, "mesh")
        col.operator("gloss.open_session")
        col.operator("gloss.send_object", icon="EXPORT")
        obj = context.active_object
        if obj is not None and obj.get("gloss_session"):
            box = layout.box()
            box.label(text=f"session {obj['gloss_session'][:8]}")
            col = box.column(align=True)
            col.label(text="Reference:")
            col.prop(s, "brush_name")
            col.row().prop(s, "reference_source", expand=True)
            if s.reference_source == "view":
                col.prop(s, "view")
            col.operator("gloss.reference", icon="EYEDROPPER")
            col = box.column(align=True)
            col.prop(s, "brush", text="Brush")
            col.prop(s, "params", text="Params")
            col.operator("gloss.fill", icon="BRUSH_DATA")
            row = box.row(align=True)
            row.operator("gloss.undo", icon="LOOP_BACK")
            row.operator("gloss.redo", icon="LOOP_FORWARDS")
            box.operator("gloss.cancel", icon="CANCEL")
        layout.prop(s, "progress", slider=True)
        layout.label(text=s.status)


CLASSES = (GlossSettings, GLOSS_OT_connect, GLOSS_OT_open, GLOSS_OT_send, GLOSS_OT_fill,
           GLOSS_OT_reference, GLOSS_OT_undo, GLOSS_OT_redo, GLOSS_OT_cancel, GLOSS_PT_panel)


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Scene.gloss = bpy.props.PointerProperty(type=GlossSettings)


def unregister():
    del bpy.types.Scene.gloss
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
