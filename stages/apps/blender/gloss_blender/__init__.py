"""GLOSS texturing in Blender: a panel (3D View > sidebar > GLOSS) that talks to `gloss serve`.

Connect to the server, open a session of one of its DAG's meshes or send the active object
(uploaded; the mesh comes back in as an object whose faces are the server's face indices),
select faces in Edit Mode, optionally make a reference brush from selected faces as a view sees
them or from a rectangle dragged on a view image (loaded into an Image Editor), and fill the
selection: progress shows in the panel, and the returned texture goes on the object's material.
Undo and redo step through the session's history, which lives in the server's store.

Built by `gloss blender-addon --out gloss_blender.zip`; install it with Edit > Preferences >
Add-ons > Install. Blender 3.4 or newer.
"""

import json
import math
import os
import tempfile

import bpy

from .client import Client, ServerError, progress_text
from .imagespace import drag_rect, pixel_to_view, view_to_pixel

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
# the session's views with images, as enum items (id, "id (w x h)", tip); kept here, since
# Blender needs the strings of dynamic enum items to outlive the items callback
_VIEWS: list[tuple[str, str, str]] = []
BRUSH_VIEW = "(brush)"  # not a view id: the DAG's brush view (Blender drops "" identifiers)
# the same views as choices for a reference from selected faces, after the DAG's brush view
_FACE_VIEWS: list[tuple[str, str, str]] = [
    (BRUSH_VIEW, "the DAG's brush view",
     "the selected faces as the view of the DAG's brush sees them")]
_DRAW: list = []  # the Image Editor draw handler of the rectangle, while registered


# --- scene state --------------------------------------------------------------------------
def _mesh_items(self, context):
    return [(m, m, f"mesh {m} of the server's DAG") for m in _MESHES] or [
        ("", "(connect first)", "")
    ]


def _view_items(self, context):
    return _VIEWS or [("", "(no view image)", "open a session of a DAG with de-lit views")]


def _face_view_items(self, context):
    return _FACE_VIEWS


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
    view: bpy.props.EnumProperty(name="View", items=_face_view_items,
                                 description="view the reference faces are seen in (one of "
                                 "the session's views, or the DAG's brush view)")
    reference_source: bpy.props.EnumProperty(
        name="From", default="view",
        items=[("view", "View", "the selected faces as the view sees them"),
               ("texture", "Texture", "the selected faces in the session's current texture")])
    region_view: bpy.props.EnumProperty(name="View image", items=_view_items,
                                        description="view whose image the rectangle is drawn "
                                        "on (a view the DAG back-projected)")
    view_image: bpy.props.StringProperty(name="Image", default="",
                                         description="the loaded view image's datablock")
    rect: bpy.props.FloatVectorProperty(name="Rectangle", size=4, default=(0, 0, 0, 0),
                                        description="x0, y0, x1, y1 in pixels of the view "
                                        "image, y down from its top (Drag rectangle sets it)")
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


def _load_png(png: bytes, name: str):
    """A Blender image `name` (sRGB) of the PNG bytes, packed into the .blend; one of that name
    before is replaced (its users now use the new one)."""
    name = name[:63]  # the longest name Blender keeps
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
    finally:
        os.remove(path)
    return image


def apply_texture(obj, png: bytes):
    """Put the PNG on the object's GLOSS image node, packed into the .blend."""
    image = _load_png(png, f"{obj.name}_albedo")
    obj.active_material.node_tree.nodes[TEXTURE_NODE].image = image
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


def _list_views(context, client: Client, sid: str) -> None:
    """The session's views with images as the View image choices and, after the DAG's brush
    view, as the View choices of a reference from faces (none where the DAG has no de-lit
    views: a reference is then made from faces as the DAG's brush view sees them)."""
    try:
        views = client.views(sid)
    except ServerError as exc:
        if exc.status != 409:
            raise
        views = []
    _VIEWS[:] = [(v["id"], f"{v['id']} ({v['width']} x {v['height']})",
                  f"view {v['id']}: its de-lit image, {v['width']} x {v['height']} px")
                 for v in views]
    _FACE_VIEWS[1:] = [(v, label, f"the selected faces as view {v} sees them")
                       for v, label, _ in _VIEWS]
    s = _settings(context)
    s.view = BRUSH_VIEW
    if _VIEWS:
        s.region_view = _VIEWS[0][0]
    s.view_image, s.rect = "", (0, 0, 0, 0)


def _view_image(context):
    """The loaded view image (a Blender image), or ServerError saying to load it."""
    image = bpy.data.images.get(_settings(context).view_image)
    if image is None:
        raise ServerError("load the view image first (Load view image)")
    return image


def _draw_rect():
    """Draw the settings' rectangle over the view image in an Image Editor that shows it."""
    context = bpy.context
    s = _settings(context)
    space, region = context.space_data, context.region
    image = bpy.data.images.get(s.view_image)
    x0, y0, x1, y1 = s.rect
    if image is None or space.image != image or not (x1 > x0 and y1 > y0):
        return
    import gpu
    from gpu_extras.batch import batch_for_shader

    width, height = image.size
    corners = [region.view2d.view_to_region(*pixel_to_view(x, y, width, height), clip=False)
               for x, y in ((x0, y0), (x1, y0), (x1, y1), (x0, y1))]
    shader = gpu.shader.from_builtin("UNIFORM_COLOR")
    batch = batch_for_shader(shader, "LINE_LOOP", {"pos": corners})
    shader.bind()
    shader.uniform_float("color", (1.0, 0.19, 0.19, 1.0))
    batch.draw(shader)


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
        _list_views(context, client, sid)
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
        _list_views(context, client, sid)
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
        view = None if s.view == BRUSH_VIEW else s.view
        job = client.brush(sid, s.brush_name, faces, view, s.reference_source)
        s.brush = s.brush_name
        return job


class GLOSS_OT_load_view(_Operator):
    bl_idname = "gloss.load_view"
    bl_label = "Load view image"
    bl_description = ("Load the chosen view's de-lit image (what a brush from it samples) and "
                      "show it in the Image Editors")

    def run(self, context):
        obj = _session_object(context)
        s = _settings(context)
        if not s.region_view:
            raise ServerError("this session has no view image: its DAG has no de-lit views "
                              "(delight before backproject); make a reference from faces")
        png = _client(context).view_image(obj["gloss_session"], s.region_view)
        image = _load_png(png, f"gloss_view_{s.region_view}")
        s.view_image, s.rect = image.name, (0, 0, 0, 0)
        shown = 0
        for window in context.window_manager.windows:
            for area in window.screen.areas:
                if area.type == "IMAGE_EDITOR":
                    area.spaces.active.image = image
                    area.tag_redraw()
                    shown += 1
        s.status = (f"view {s.region_view} in {shown} Image Editor(s): Drag rectangle on it"
                    if shown else f"view {s.region_view} loaded as image {image.name}: open "
                    "an Image Editor on it to drag a rectangle")
        return {"FINISHED"}


class GLOSS_OT_view_rect(_Operator):
    bl_idname = "gloss.view_rect"
    bl_label = "Drag rectangle"
    bl_description = ("Drag a rectangle on the view image in an Image Editor (Esc: cancel); "
                      "from a script, give x0, y0, x1, y1 in pixels of the image")

    x0: bpy.props.FloatProperty(name="x0", description="left edge, pixels from the left")
    y0: bpy.props.FloatProperty(name="y0", description="top edge, pixels from the top")
    x1: bpy.props.FloatProperty(name="x1", description="right edge, pixels from the left")
    y1: bpy.props.FloatProperty(name="y1", description="bottom edge, pixels from the top")

    def run(self, context):
        width, height = _view_image(context).size
        x0, y0, x1, y1 = self.x0, self.y0, self.x1, self.y1
        if not (0 <= x0 < x1 <= width and 0 <= y0 < y1 <= height):
            raise ServerError(f"the rectangle ({x0:g}, {y0:g}, {x1:g}, {y1:g}) must have "
                              f"x0 < x1 and y0 < y1 inside the {width} x {height} image")
        s = _settings(context)
        s.rect = (x0, y0, x1, y1)
        s.status = f"rectangle {x0:.0f}, {y0:.0f}, {x1:.0f}, {y1:.0f} on {s.region_view}"
        return {"FINISHED"}

    def invoke(self, context, event):
        try:
            _view_image(context)
        except ServerError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self._start = self._end = None
        self._before = tuple(_settings(context).rect)
        context.window_manager.modal_handler_add(self)
        _settings(context).status = "drag a rectangle on the view image (Esc: cancel)"
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        if event.type in ("ESC", "RIGHTMOUSE"):
            _settings(context).rect = self._before
            _settings(context).status = "no rectangle dragged"
            self._redraw(context)
            return {"CANCELLED"}
        at = self._pixel(context, event)
        if event.type == "LEFTMOUSE" and event.value == "PRESS" and at is not None:
            self._start = self._end = at
        elif event.type == "MOUSEMOVE" and self._start is not None and at is not None:
            self._end = at
            _settings(context).rect = drag_rect(self._start, at)
            self._redraw(context)
        elif event.type == "LEFTMOUSE" and event.value == "RELEASE" and self._start is not None:
            self.x0, self.y0, self.x1, self.y1 = drag_rect(self._start, self._end)
            self._redraw(context)
            return self.execute(context)
        else:
            return {"PASS_THROUGH"}  # zoom and pan the Image Editor meanwhile
        return {"RUNNING_MODAL"}

    def _pixel(self, context, event):
        """The mouse in pixels of the view image, when it is over an Image Editor showing it
        (the image region's view2d maps region pixels to the image's [0, 1] square)."""
        image = _view_image(context)
        for area in context.window.screen.areas:
            if area.type != "IMAGE_EDITOR" or area.spaces.active.image != image:
                continue
            for region in area.regions:
                if (region.type == "WINDOW" and region.x <= event.mouse_x < region.x + region.width
                        and region.y <= event.mouse_y < region.y + region.height):
                    u, v = region.view2d.region_to_view(event.mouse_x - region.x,
                                                        event.mouse_y - region.y)
                    return view_to_pixel(u, v, *image.size)
        return None

    def _redraw(self, context):
        for area in context.window.screen.areas:
            if area.type == "IMAGE_EDITOR":
                area.tag_redraw()


class GLOSS_OT_region_reference(_JobOperator):
    bl_idname = "gloss.region_reference"
    bl_label = "Reference from view region"
    bl_description = ("Make a brush (the name in Name) from the faces the view sees inside the "
                      "rectangle on its image; the next fills use it")

    def start(self, context, client, sid):
        s = _settings(context)
        x0, y0, x1, y1 = s.rect
        if not (s.view_image and x1 > x0 and y1 > y0):
            raise ServerError("drag a rectangle on the view image first (Load view image, "
                              "then Drag rectangle)")
        job = client.brush_from_rect(sid, s.brush_name, s.region_view, [x0, y0, x1, y1])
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
            _draw_region(box.column(align=True), s)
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


def _draw_region(col, s) -> None:
    """The controls of a reference from a rectangle on a view image."""
    col.label(text="Or from a rectangle on a view:")
    col.prop(s, "region_view", text="")
    col.operator("gloss.load_view", icon="IMAGE_DATA")
    col.operator("gloss.view_rect", icon="SELECT_SET")
    col.prop(s, "rect", text="")
    col.operator("gloss.region_reference", icon="EYEDROPPER")


class GLOSS_PT_image_panel(bpy.types.Panel):
    """Beside the view image: the same rectangle controls, in the Image Editor's sidebar."""

    bl_label = "GLOSS reference"
    bl_space_type = "IMAGE_EDITOR"
    bl_region_type = "UI"
    bl_category = "GLOSS"

    def draw(self, context):
        s = _settings(context)
        obj = context.active_object
        if obj is None or not obj.get("gloss_session"):
            self.layout.label(text="select a GLOSS session's object")
            return
        self.layout.prop(s, "brush_name")
        _draw_region(self.layout.column(align=True), s)
        self.layout.label(text=s.status)


CLASSES = (GlossSettings, GLOSS_OT_connect, GLOSS_OT_open, GLOSS_OT_send, GLOSS_OT_fill,
           GLOSS_OT_reference, GLOSS_OT_load_view, GLOSS_OT_view_rect, GLOSS_OT_region_reference,
           GLOSS_OT_undo, GLOSS_OT_redo, GLOSS_OT_cancel, GLOSS_PT_panel, GLOSS_PT_image_panel)


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Scene.gloss = bpy.props.PointerProperty(type=GlossSettings)
    _DRAW.append(bpy.types.SpaceImageEditor.draw_handler_add(_draw_rect, (), "WINDOW",
                                                             "POST_PIXEL"))


def unregister():
    while _DRAW:
        bpy.types.SpaceImageEditor.draw_handler_remove(_DRAW.pop(), "WINDOW")
    del bpy.types.Scene.gloss
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
