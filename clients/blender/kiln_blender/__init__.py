"""kiln live bake: a Blender add-on (extension) that bakes the open scene's diffuse global
illumination on a kiln server while the artist edits, and shows the lightmap on the objects.

In the sidebar (View3D > Sidebar > kiln): the server URL and editor token, Connect (uploads
the open scene, or binds to the server's scene by names), Show lightmap with an exposure,
and the server's progress and error estimate. While connected, edits stream from depsgraph
updates, coalesced to at most one batch every `session.SYNC_INTERVAL` seconds.

Scripted (headless, e.g. `blender -b` or the `bpy` module):

    import kiln_blender
    kiln_blender.connect("ws://127.0.0.1:7878/ws", token)
    bpy.data.objects["Cube"].location.x += 0.5
    kiln_blender.sync()
    kiln_blender.wait_converged(120)
    kiln_blender.lightmap_image(0)      # a bpy image of page 0, lux
"""


import bpy

from . import live as _live
from .live import KilnBlenderError  # noqa: F401  (part of the scripted API)

_current: _live.Session | None = None
_dirty = False


# -- scripted API ---------------------------------------------------------------------------

def connect(url: str, token: str | None = None, upload: bool = True) -> dict:
    """Connects to a kiln server (ws://host:port/ws) as an editor. With `upload`, the open
    scene replaces the server's; without, the server's scene is bound by object names.
    Returns the server's scene message."""
    global _current
    disconnect()
    s = _live.Session(url, token)
    try:
        scene = s.connect(upload=upload)
    except Exception:
        s.close()
        raise
    _current = s
    return scene


def disconnect() -> None:
    global _current
    if _current is not None:
        _current.close()
    _current = None


def session() -> _live.Session:
    if _current is None:
        raise KilnBlenderError("not connected: call kiln_blender.connect(url, token) first")
    return _current


def sync() -> int:
    """Sends what changed since the last sync (one batch); returns the number of edits."""
    return session().sync()


def wait_converged(timeout: float = 120.0) -> dict:
    """Syncs, waits until the server's lightmap is converged with every edit sent and
    updates the page images; returns the last state's message."""
    s = session()
    s.sync()
    return s.wait_converged(timeout)


def lightmap_image(page: int = 0):
    """The Blender image of a lightmap page (RGB lux, rows bottom-up), or None."""
    session().update_images()
    return session().lightmap_image(page)


def show_lightmap(on: bool = True, exposure: float = 0.0) -> None:
    """Shows the lightmap on the objects' materials, or their own surfaces again."""
    session().update_images()
    session().show_lightmap(on, exposure)


# -- UI -------------------------------------------------------------------------------------

class KilnSettings(bpy.types.PropertyGroup):
    url: bpy.props.StringProperty(name="URL", default="ws://127.0.0.1:7878/ws")
    token: bpy.props.StringProperty(name="Token", subtype="PASSWORD")
    upload: bpy.props.BoolProperty(
        name="Upload scene", default=True,
        description="Send the open scene to the server (off: bind to the server's scene by names)")
    show: bpy.props.BoolProperty(
        name="Show lightmap", default=False,
        update=lambda self, ctx: _current and show_lightmap(self.show, self.exposure))
    exposure: bpy.props.FloatProperty(
        name="Exposure", default=0.0, soft_min=-10, soft_max=10,
        update=lambda self, ctx: _current and self.show and show_lightmap(True, self.exposure))


class KILN_OT_connect(bpy.types.Operator):
    bl_idname = "kiln.connect"
    bl_label = "Connect"
    bl_description = "Connect to the kiln server and bake the scene live"

    def execute(self, context):
        k = context.scene.kiln
        try:
            connect(k.url, k.token or None, upload=k.upload)
        except Exception as e:  # the panel shows why
            self.report({"ERROR"}, f"kiln: {e}")
            return {"CANCELLED"}
        if not bpy.app.timers.is_registered(_tick):
            bpy.app.timers.register(_tick, first_interval=_live.SYNC_INTERVAL)
        return {"FINISHED"}


class KILN_OT_disconnect(bpy.types.Operator):
    bl_idname = "kiln.disconnect"
    bl_label = "Disconnect"

    def execute(self, context):
        disconnect()
        return {"FINISHED"}


class KILN_PT_panel(bpy.types.Panel):
    bl_label = "kiln"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "kiln"

    def draw(self, context):
        k = context.scene.kiln
        col = self.layout.column()
        col.prop(k, "url")
        col.prop(k, "token")
        col.prop(k, "upload")
        if _current is None:
            col.operator("kiln.connect")
            return
        col.operator("kiln.disconnect")
        col.label(text=f"State: {_current.state}")
        e = _current.estimate or {}
        if e:
            col.label(text=f"Error ≈ {e.get('rms_lux', 0):.3g} lx RMS")
            col.label(text=f"Pending updates: {e.get('pending_updates', 0)}")
            col.label(text="Converged" if e.get("converged") else "Baking…")
        col.label(text=f"Edits sent: {_current.edits_sent}")
        col.prop(k, "show")
        col.prop(k, "exposure")


def _tick():
    """Main-thread timer while connected: syncs edits the depsgraph reported, shows new
    states in the page images."""
    global _dirty
    if _current is None:
        return None
    try:
        if _dirty:
            _dirty = False
            _current.sync()
        if _current.update_images():
            for area in bpy.context.screen.areas if bpy.context.screen else []:
                area.tag_redraw()
    except Exception as e:
        _current.state = f"error: {e}"
    return _live.SYNC_INTERVAL


@bpy.app.handlers.persistent
def _on_depsgraph(scene, depsgraph):
    global _dirty
    if _current is not None and depsgraph.id_type_updated("OBJECT") \
            or _current is not None and depsgraph.id_type_updated("LIGHT") \
            or _current is not None and depsgraph.id_type_updated("MATERIAL"):
        _dirty = True


_classes = (KilnSettings, KILN_OT_connect, KILN_OT_disconnect, KILN_PT_panel)


def register():
    for c in _classes:
        bpy.utils.register_class(c)
    bpy.types.Scene.kiln = bpy.props.PointerProperty(type=KilnSettings)
    bpy.app.handlers.depsgraph_update_post.append(_on_depsgraph)


def unregister():
    disconnect()
    if _on_depsgraph in bpy.app.handlers.depsgraph_update_post:
        bpy.app.handlers.depsgraph_update_post.remove(_on_depsgraph)
    del bpy.types.Scene.kiln
    for c in reversed(_classes):
        bpy.utils.unregister_class(c)
