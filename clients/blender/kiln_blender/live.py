"""A live session with a kiln server: the open scene uploaded (or bound by names), its
changes sent as edits, and the lightmap pages shown in Blender images on the objects.

The websocket client (kiln_client, asyncio) runs on a thread of its own; Blender's data is
only touched on the thread that calls in (Blender's main thread). Page contents cross over as
copies taken inside the client's loop, so an image always holds one whole published state.

Sync is by difference: the scene as last sent is kept (object matrices, light values,
material values, which objects exist), and `sync` sends what differs now as one `edits`
batch. A drag that moves an object through a hundred positions between two syncs sends one
edit; the add-on's timer syncs at most every `SYNC_INTERVAL` seconds while depsgraph
updates keep coming.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import tempfile
import threading
import urllib.error
import urllib.request

import bpy
import numpy as np

from . import convert

#: Least seconds between two syncs while the artist edits.
SYNC_INTERVAL = 0.2
#: Name of the UV map that holds the atlas coordinates, and of the face attribute of pages.
UV_MAP = "kiln_lightmap"
PAGE_ATTRIBUTE = "kiln_page"
#: The node group that reads the lightmap on every material it is shown on.
GROUP = "kiln lightmap"


def image_name(page: int) -> str:
    return f"kiln lightmap {page}"


class KilnBlenderError(Exception):
    """A request the server refused, or a scene the add-on cannot bind; says why."""


class Session:
    def __init__(self, url: str, token: str | None):
        from kiln_client import Client, http_url  # bundled wheel inside Blender, pip elsewhere

        self._client_class = Client
        self.url = url
        self.http = http_url(url)
        self.token = token
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, name="kiln", daemon=True)
        self.thread.start()
        self.client = None
        self.sent: dict | None = None
        #: Material names the server has (an added object's material is added once).
        self.materials: set[str] = set()
        self.estimate: dict | None = None
        self.shown_seq: int | None = None
        #: The page layout the UVs were taken for, and objects sent whose UVs are still to
        #: come (their charts exist once the server has applied the edit).
        self.uv_layout: str | None = None
        self.uvs_wanted: set[str] = set()
        self.edits_sent = 0
        self.syncs = 0
        self.state = "disconnected"

    # -- the client's loop ------------------------------------------------------------

    def run(self, coro, timeout: float | None = 60.0):
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout)

    def close(self) -> None:
        if self.client is not None:
            try:
                self.run(self.client.close(), 5)
            except Exception:
                pass
        self.client = None
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(5)
        self.state = "disconnected"

    # -- HTTP -------------------------------------------------------------------------

    def _request(self, method: str, path: str, body: bytes | None = None, timeout: float = 600):
        req = urllib.request.Request(self.http + path, data=body, method=method)
        if self.token:
            req.add_header("Authorization", f"Bearer {self.token}")
        try:
            with urllib.request.urlopen(req, timeout=timeout) as r:
                return r.read()
        except urllib.error.HTTPError as e:
            detail = e.read().decode("utf-8", "replace")
            try:
                d = json.loads(detail)
                detail = f"{d.get('code')}: {d.get('message')}"
            except ValueError:
                pass
            raise KilnBlenderError(f"{method} {path}: {e.code} {detail}") from None

    # -- connecting -------------------------------------------------------------------

    def connect(self, upload: bool = True) -> dict:
        """Uploads the open scene (or, with upload=False, binds to the server's scene by
        names), connects as an editor and subscribes to every page in f32."""
        if upload:
            self.state = "uploading"
            self.upload()
        self.state = "connecting"
        self.client = self.run(self._client_class.connect(
            self.url, role="editor", token=self.token, client="kiln_blender"))
        self.run(self.client.subscribe("f32"))
        scene = self.run(self.client.scene())
        self.materials = {m["material"]["name"] for m in scene["materials"]}
        self.sent = capture(bpy.context.scene)
        missing = [n for n, v in self.sent["objects"].items()
                   if v[0] == "mesh" and n not in {o["name"] for o in scene["objects"]}]
        if missing:
            raise KilnBlenderError(
                "the server's scene has no objects named " + ", ".join(sorted(missing))
                + "; connect with upload to send this scene")
        self.state = "connected"
        self.refresh_uvs()
        return scene

    def upload(self) -> dict:
        """Writes the open scene with Blender's glTF exporter (lights, Standard lighting
        units, modifiers applied) and sends it with `PUT /scene`."""
        fd, path = tempfile.mkstemp(suffix=".glb", prefix="kiln-upload-")
        os.close(fd)
        try:
            bpy.ops.export_scene.gltf(
                filepath=path, export_format="GLB", export_lights=True, export_cameras=False,
                export_apply=True, export_yup=True, export_import_convert_lighting_mode="SPEC",
                export_extras=False, use_selection=False, export_animations=False)
            glb = open(path, "rb").read()
        finally:
            os.unlink(path)
        name = bpy.path.basename(bpy.data.filepath) or "blender"
        name = "".join(c if c.isalnum() or c in "._- " else "_" for c in name)[:120]
        from kiln_client import KilnError, upload_scene

        try:
            return upload_scene(self.url, self.token, glb, f"{name}.glb")
        except KilnError as e:
            raise KilnBlenderError(f"PUT /scene: {e}") from None

    # -- edits ------------------------------------------------------------------------

    def sync(self) -> int:
        """Sends what changed in the open scene since the last sync as one batch; returns the
        number of edits."""
        if self.client is None:
            raise KilnBlenderError("not connected")
        now = capture(bpy.context.scene)
        edits = difference(self.sent, now, self.materials)
        self.uvs_wanted |= {e["name"] for e in edits if e["edit"] == "add_object"}
        self.syncs += 1
        if edits:
            self.run(self.client.edits(edits))
            self.edits_sent += len(edits)
        self.sent = now
        return len(edits)

    def wait_converged(self, timeout: float = 120.0) -> dict:
        """Waits until the lightmap equals a fresh bake of every edit sent, then shows it."""
        state = self.run(self.client.wait_converged(timeout), timeout + 10)
        self.refresh_uvs()
        self.update_images()
        return state

    # -- the lightmap in Blender ------------------------------------------------------

    def _pages(self):
        async def copy():
            c = self.client.cache
            return c.seq, [p.copy() for p in c.pages]
        return self.run(copy())

    def update_images(self) -> bool:
        """Copies the latest whole state into one float image per page (rows bottom-up, as
        Blender stores them; lux in RGB, alpha 1). True when anything changed."""
        if self.client is None or self.client.cache is None:
            return False
        seq, pages = self._pages()
        if seq is None or seq == self.shown_seq:
            return False
        for i, page in enumerate(pages):
            h, w, _ = page.shape
            img = bpy.data.images.get(image_name(i))
            if img is None or tuple(img.size) != (w, h):
                if img is not None:
                    bpy.data.images.remove(img)
                img = bpy.data.images.new(image_name(i), w, h, alpha=True, float_buffer=True)
                img.colorspace_settings.is_data = True
            rgba = np.ones((h, w, 4), dtype=np.float32)
            rgba[:, :, :3] = page[::-1]
            img.pixels.foreach_set(rgba.ravel())
            img.update()
        self.shown_seq = seq
        if self.client.last_state is not None:
            self.estimate = self.client.last_state.get("estimate")
        if self.uvs_wanted or self.uv_layout != json.dumps(self.client.welcome["pages"]):
            self.refresh_uvs()
        return True

    def lightmap_image(self, page: int):
        return bpy.data.images.get(image_name(page))

    def refresh_uvs(self) -> None:
        """Gives every lightmapped mesh the server's atlas coordinates (UV map
        `kiln_lightmap`) and pages (face attribute `kiln_page`)."""
        layout = json.dumps(self.client.welcome["pages"]) if self.client else None
        data = json.loads(self._request("GET", "/lightmap/uvs.json"))
        pages = data["pages"]
        for o in data["objects"]:
            obj = bpy.data.objects.get(o["name"])
            if obj is None or obj.type != "MESH":
                continue
            assign_uvs(obj, o, pages)
            self.uvs_wanted.discard(o["name"])
        self.uv_layout = layout

    def show_lightmap(self, on: bool, exposure: float = 0.0) -> None:
        """Shows the lightmap on every lightmapped object's materials (emission = base
        colour x lux / (683 pi) x 2^exposure, Blender's photometric scale), or shows the
        materials as they were."""
        group = lightmap_group(len(self.client.welcome["pages"]))
        for obj in bpy.context.scene.objects:
            if obj.type != "MESH" or UV_MAP not in obj.data.uv_layers:
                continue
            for slot in obj.material_slots:
                if slot.material is not None:
                    show_on_material(slot.material, group, on, exposure)


# -- scene capture and difference ------------------------------------------------------------

def _matrix(m) -> tuple:
    return tuple(tuple(row) for row in m)


def capture(scene) -> dict:
    """What sync compares: per object its kind, world matrix and materials or light values;
    per material its albedo and emission."""
    objects = {}
    materials = {}
    for obj in scene.objects:
        if obj.type == "MESH":
            mats = tuple(s.material.name if s.material else None for s in obj.material_slots)
            objects[obj.name] = ("mesh", _matrix(obj.matrix_world), mats)
            for s in obj.material_slots:
                if s.material is not None:
                    materials[s.material.name] = tuple(
                        tuple(v) if v is not None else None
                        for v in convert.material_values(s.material))
        elif obj.type == "LIGHT" and obj.data.type in ("POINT", "SPOT", "SUN"):
            light = obj.data
            values = (light.type, json.dumps(convert.light_intensity(light)),
                      tuple(convert.light_color(light)), json.dumps(convert.spot_profile(light)))
            objects[obj.name] = ("light", _matrix(obj.matrix_world), light.name, values)
    return {"objects": objects, "materials": materials}


def _transform(obj_name: str) -> dict:
    return convert.object_transform(bpy.data.objects[obj_name].matrix_world)


def difference(before: dict, now: dict, materials: set[str]) -> list[dict]:
    """The edits that take the server from `before` to `now`; `materials` (the server's
    material names) gains those the edits add."""
    edits = []
    old, new = before["objects"], now["objects"]
    for name, v in old.items():
        if name not in new:
            if v[0] == "mesh":
                edits.append({"edit": "remove_object", "object": name})
            else:
                edits.append({"edit": "remove_light", "light": v[2]})
    for name, v in new.items():
        was = old.get(name)
        if was is None:
            edits.extend(added(name, v, materials))
            continue
        if v[0] == "mesh" and v[1] != was[1]:
            edits.append({"edit": "move_object", "object": name, "transform": _transform(name)})
        elif v[0] == "light":
            change = {}
            obj = bpy.data.objects[name]
            if v[1] != was[1]:
                change["position"], change["rotation"] = convert.light_placement(obj.matrix_world)
            if v[3] != was[3]:
                change["intensity"] = convert.light_intensity(obj.data)
                change["color"] = convert.light_color(obj.data)
                profile = convert.spot_profile(obj.data)
                if profile is not None:
                    change["profile"] = profile
            if change:
                edits.append({"edit": "modify_light", "light": v[2], "change": change})
    for name, (albedo, emission) in now["materials"].items():
        was = before["materials"].get(name)
        if was is None:
            continue
        change = {}
        if albedo is not None and albedo != was[0]:
            change["albedo"] = list(albedo)
        if emission is not None and emission != was[1]:
            change["emission"] = list(emission)
        if change:
            edits.append({"edit": "change_material", "material": name, "change": change})
    return edits


def added(name: str, v: tuple, materials: set[str]) -> list[dict]:
    """Edits that add a Blender object the server has not seen: its triangulated evaluated
    mesh (kiln's frame) and the object (one material, the first slot's; a material the
    server lacks is added first), or a light."""
    obj = bpy.data.objects[name]
    if v[0] == "light":
        light = obj.data
        position, rotation = convert.light_placement(obj.matrix_world)
        profile = convert.spot_profile(light) or {"kind": "isotropic"}
        aperture = {"shape": "directional", "angular_radius": 0.0} if light.type == "SUN" \
            else {"shape": "point"}
        return [{"edit": "add_light", "light": {
            "name": light.name, "position": position, "rotation": rotation,
            "aperture": aperture, "profile": profile,
            "intensity": convert.light_intensity(light), "color": convert.light_color(light)}}]
    depsgraph = bpy.context.evaluated_depsgraph_get()
    mesh = obj.evaluated_get(depsgraph).to_mesh()
    try:
        mesh.calc_loop_triangles()
        positions = [convert.point(v.co) for v in mesh.vertices]
        indices = [i for t in mesh.loop_triangles for i in t.vertices]
    finally:
        obj.evaluated_get(depsgraph).to_mesh_clear()
    edits = []
    material = obj.material_slots[0].material if obj.material_slots else None
    mat_name = material.name if material is not None else "kiln default"
    if mat_name not in materials:
        albedo, emission = convert.material_values(material) if material else ([0.8] * 3, None)
        edits.append({"edit": "add_material", "material": {
            "name": mat_name, "albedo": list(albedo or [0.8] * 3),
            "emission": list(emission or [0.0] * 3), "double_sided": False}})
        materials.add(mat_name)
    edits.append({"edit": "add_mesh", "name": f"{name}.kiln", "positions": positions,
                  "indices": indices})
    edits.append({"edit": "add_object", "name": name, "mesh": f"{name}.kiln",
                  "materials": [mat_name], "transform": _transform(name)})
    return edits


# -- UVs and materials ---------------------------------------------------------------------

def assign_uvs(obj, server: dict, pages: list[dict]) -> int:
    """Writes the server's atlas coordinates onto the object's mesh, triangle by triangle:
    each server triangle is found among the mesh's loop triangles by its corners (in kiln's
    frame), so the exporter's triangle order does not matter. Returns the triangles matched."""
    mesh = obj.data
    mesh.calc_loop_triangles()
    positions = np.array(server["positions"], dtype=np.float64).reshape(-1, 3, 3)
    uvs = np.array(server["uvs"], dtype=np.float64).reshape(-1, 3, 2)
    tri_pages = server["pages"]
    key = lambda p: tuple(round(c, 4) for c in p)  # noqa: E731
    by_corner = {}
    for t in mesh.loop_triangles:
        corners = [key(convert.point(mesh.vertices[v].co)) for v in t.vertices]
        by_corner[tuple(sorted(corners))] = (t, corners)
    if UV_MAP not in mesh.uv_layers:
        mesh.uv_layers.new(name=UV_MAP)
    layer = mesh.uv_layers[UV_MAP]
    if PAGE_ATTRIBUTE not in mesh.attributes:
        mesh.attributes.new(PAGE_ATTRIBUTE, "INT", "FACE")
    attr = mesh.attributes[PAGE_ATTRIBUTE]
    matched = 0
    for k in range(len(positions)):
        corners = [key(p) for p in positions[k]]
        hit = by_corner.get(tuple(sorted(corners)))
        if hit is None:
            continue
        t, mine = hit
        page = tri_pages[k]
        w, h = pages[page]["width"], pages[page]["height"]
        for j, loop in enumerate(t.loops):
            i = corners.index(mine[j])
            x, y = uvs[k][i]
            layer.data[loop].uv = (x / w, 1.0 - y / h)
        attr.data[t.polygon_index].value = page
        matched += 1
    mesh.update()
    return matched


def lightmap_group(pages: int):
    """The node group that reads the lux of a surface: the page image its `kiln_page`
    picks, at `kiln_lightmap`; rebuilt when the page count changes."""
    group = bpy.data.node_groups.get(GROUP)
    if group is not None and group.get("kiln_pages") == pages:
        return group
    if group is None:
        group = bpy.data.node_groups.new(GROUP, "ShaderNodeTree")
        group.interface.new_socket("Lux", in_out="OUTPUT", socket_type="NodeSocketColor")
    group.nodes.clear()
    out = group.nodes.new("NodeGroupOutput")
    uv = group.nodes.new("ShaderNodeUVMap")
    uv.uv_map = UV_MAP
    page_attr = group.nodes.new("ShaderNodeAttribute")
    page_attr.attribute_type = "GEOMETRY"
    page_attr.attribute_name = PAGE_ATTRIBUTE
    result = None
    for p in range(max(pages, 1)):
        tex = group.nodes.new("ShaderNodeTexImage")
        tex.image = bpy.data.images.get(image_name(p))
        tex.interpolation = "Linear"
        group.links.new(uv.outputs["UV"], tex.inputs["Vector"])
        if result is None:
            result = tex.outputs["Color"]
            continue
        is_page = group.nodes.new("ShaderNodeMath")
        is_page.operation = "COMPARE"
        is_page.inputs[1].default_value = p
        is_page.inputs[2].default_value = 0.5
        group.links.new(page_attr.outputs["Fac"], is_page.inputs[0])
        mix = group.nodes.new("ShaderNodeMix")
        mix.data_type = "RGBA"
        group.links.new(is_page.outputs["Value"], mix.inputs["Factor"])
        group.links.new(result, mix.inputs["A"])
        group.links.new(tex.outputs["Color"], mix.inputs["B"])
        result = mix.outputs["Result"]
    group.links.new(result, out.inputs["Lux"])
    group["kiln_pages"] = pages
    return group


def show_on_material(material, group, on: bool, exposure: float) -> None:
    """Switches the material's output between its own surface and the lightmapped one."""
    if not convert.uses_nodes(material):
        if bpy.app.version >= (5, 0, 0):
            return
        material.use_nodes = True
    nodes, links = material.node_tree.nodes, material.node_tree.links
    output = next((n for n in nodes if n.type == "OUTPUT_MATERIAL" and n.is_active_output), None)
    if output is None:
        return
    node = nodes.get("kiln lightmap")
    if node is None:
        node = nodes.new("ShaderNodeGroup")
        node.name = "kiln lightmap"
        node.label = "kiln lightmap"
    node.node_tree = group
    emit = nodes.get("kiln emission")
    if emit is None:
        emit = nodes.new("ShaderNodeEmission")
        emit.name = "kiln emission"
        tint = nodes.new("ShaderNodeMix")
        tint.name = "kiln tint"
        tint.data_type = "RGBA"
        tint.blend_type = "MULTIPLY"
        tint.inputs["Factor"].default_value = 1.0
        links.new(node.outputs["Lux"], tint.inputs["B"])
        links.new(tint.outputs["Result"], emit.inputs["Color"])
    tint = nodes["kiln tint"]
    bsdf = convert.principled(material)
    albedo, _ = convert.material_values(material)
    tint.inputs["A"].default_value = list(albedo or [0.8] * 3) + [1.0]
    if bsdf is not None and bsdf.inputs["Base Color"].is_linked:
        links.new(bsdf.inputs["Base Color"].links[0].from_socket, tint.inputs["A"])
    emit.inputs["Strength"].default_value = 2.0 ** exposure / (convert.WATTS_TO_LUMENS * math.pi)
    surface = output.inputs["Surface"]
    if on:
        if surface.is_linked and surface.links[0].from_node != emit:
            material["kiln_surface"] = surface.links[0].from_node.name
        links.new(emit.outputs["Emission"], surface)
    else:
        original = nodes.get(material.get("kiln_surface", ""))
        if original is not None:
            links.new(original.outputs[0], surface)
        elif surface.is_linked and surface.links[0].from_node == emit:
            links.remove(surface.links[0])
