"""The Blender add-on, headless in `bpy` (Blender as a Python module, from PyPI), against a
real `kiln serve` (the binary the Rust build made): a Blender-made scene is opened, the
add-on uploads it, an object is moved, a light's power changed and a cube added; once
converged, the lightmap image inside Blender equals the server's `/lightmap/{page}.exr`, and
that equals `kiln bake --journal` (a bake from scratch of the same final scene) bit for bit.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np
import OpenEXR
import pytest

import bpy

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT / "clients" / "blender"))

import kiln_blender  # noqa: E402
from kiln_blender import convert, live  # noqa: E402

TOKEN = "blender-add-on-test-token-0123"
SCENE = ROOT / "tests" / "data" / "cornell_point.glb"


def kiln_binary() -> Path:
    if "KILN_BIN" in os.environ:
        return Path(os.environ["KILN_BIN"])
    for profile in ("debug", "release"):
        p = ROOT / "target" / profile / "kiln"
        if p.exists():
            return p
    pytest.fail("no kiln binary: build it with `cargo build` (or set KILN_BIN)")


class Server:
    """`kiln serve` on the cornell demo (which the upload replaces), with a journal."""

    def __init__(self):
        self.dir = tempfile.TemporaryDirectory(prefix="kiln-blender-")
        d = Path(self.dir.name)
        (d / "token").write_text(TOKEN)
        self.journal = d / "journal"
        self.proc = subprocess.Popen(
            [str(kiln_binary()), "serve", "--demo", "cornell", "--listen", "127.0.0.1:0",
             "--device", "cpu", "--paths", "3000", "--budget", "48", "--texel-density", "5",
             "--step-updates", "8", "--token-file", str(d / "token"),
             "--journal", str(self.journal)],
            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        line = self.proc.stdout.readline().strip()
        assert line.startswith("listening on http://"), line
        self.http = line[len("listening on "):]
        self.ws = self.http.replace("http://", "ws://") + "/ws"

    def exr(self, path: Path) -> np.ndarray:
        with OpenEXR.File(str(path)) as f:
            return f.channels()["RGB"].pixels.copy()

    def page(self, page: int) -> np.ndarray:
        path = Path(self.dir.name) / f"served{page}.exr"
        with urllib.request.urlopen(f"{self.http}/lightmap/{page}.exr", timeout=30) as r:
            path.write_bytes(r.read())
        return self.exr(path)

    def stop(self):
        self.proc.kill()
        self.proc.wait()


@pytest.fixture
def server():
    s = Server()
    yield s
    kiln_blender.disconnect()
    s.stop()
    s.dir.cleanup()


@pytest.fixture(autouse=True)
def blender_scene():
    """A fresh Blender with the Blender-exported cornell box (a point light) opened."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=str(SCENE))
    kiln_blender.register()
    yield
    kiln_blender.unregister()


def image_pixels(page: int) -> np.ndarray:
    """A page image as Blender holds it, turned to the server's row order (top row first)."""
    img = kiln_blender.lightmap_image(page)
    w, h = img.size
    px = np.empty(w * h * 4, dtype=np.float32)
    img.pixels.foreach_get(px)
    return px.reshape(h, w, 4)[::-1, :, :3]


def bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float32).view(np.uint32)


def server_scene() -> dict:
    s = kiln_blender.session()
    return s.run(s.client.scene())


def test_edits_in_blender_bake_live_to_exactly_a_fresh_bake(server):
    scene = kiln_blender.connect(server.ws, TOKEN)
    blender_meshes = {o.name for o in bpy.context.scene.objects if o.type == "MESH"}
    assert {o["name"] for o in scene["objects"]} == blender_meshes
    # The upload carries the exporter's units: the light's candela is what the add-on's
    # conversion gives, so later power edits are on the same scale.
    light = bpy.data.objects["CeilingPoint"]
    served = scene["lights"][0]["light"]
    assert served["name"] == light.data.name
    assert served["intensity"]["candela"] == pytest.approx(
        convert.light_intensity(light.data)["candela"], rel=1e-5)
    for o in scene["objects"]:
        mine = convert.object_transform(bpy.data.objects[o["name"]].matrix_world)
        for k in ("translation", "rotation", "scale"):
            assert o["transform"][k] == pytest.approx(mine[k], abs=1e-5), (o["name"], k)
    kiln_blender.wait_converged(120)
    before = image_pixels(0)
    assert before.max() > 0

    # Move a box, double the light, add a cube: one sync, one batch.
    bpy.data.objects["ShortBox"].location.x += 0.15
    light.data.energy *= 2
    bpy.ops.mesh.primitive_cube_add(size=0.3, location=(-0.3, 0.3, 0.15))
    cube = bpy.context.active_object
    assert kiln_blender.sync() == 5  # move, light, the cube's material, mesh and object
    state = kiln_blender.wait_converged(120)
    assert state["estimate"]["converged"]
    after = server_scene()
    assert cube.name in {o["name"] for o in after["objects"]}
    moved = next(o for o in after["objects"] if o["name"] == "ShortBox")
    assert moved["transform"]["translation"][0] == pytest.approx(
        convert.object_transform(bpy.data.objects["ShortBox"].matrix_world)["translation"][0])
    assert after["lights"][0]["light"]["intensity"]["candela"] == pytest.approx(
        2 * served["intensity"]["candela"], rel=1e-5)

    # The added cube has atlas texels, a UV map and a lit page.
    assert live.UV_MAP in cube.data.uv_layers
    s = kiln_blender.session()
    pages = len(s.client.cache.pages)
    served_pages = [server.page(p) for p in range(pages)]
    for p in range(pages):
        assert np.array_equal(bits(image_pixels(p)), bits(served_pages[p])), f"page {p}"
    assert not np.array_equal(bits(image_pixels(0)), bits(before))

    # The lightmap shows on the materials and comes off again.
    kiln_blender.show_lightmap(True)
    mat = bpy.data.objects["ShortBox"].material_slots[0].material
    out = next(n for n in mat.node_tree.nodes if n.type == "OUTPUT_MATERIAL")
    assert out.inputs["Surface"].links[0].from_node.name == "kiln emission"
    kiln_blender.show_lightmap(False)
    assert out.inputs["Surface"].links[0].from_node.name != "kiln emission"

    # A bake from scratch of the scene the journal ends in gives the same bits.
    kiln_blender.disconnect()
    baked = Path(server.dir.name) / "baked.exr"
    subprocess.run([str(kiln_binary()), "bake", "--journal", str(server.journal),
                    "--device", "cpu", "--out", str(baked)], check=True,
                   stderr=subprocess.DEVNULL)
    for p in range(pages):
        name = baked if p == 0 else baked.with_name(f"baked-page{p}.exr")
        assert np.array_equal(bits(server.exr(name)), bits(served_pages[p])), f"page {p}"


def test_a_drag_sends_a_few_edits_not_hundreds(server):
    kiln_blender.connect(server.ws, TOKEN)
    box = bpy.data.objects["TallBox"]
    start = time.monotonic()
    next_tick = start + live.SYNC_INTERVAL
    # A second of dragging at 100 updates a second, the add-on's timer ticking between.
    for i in range(100):
        box.location.y += 0.002
        bpy.context.view_layer.update()  # runs the depsgraph handler, as an edit does
        if time.monotonic() >= next_tick:
            kiln_blender._tick()
            next_tick = time.monotonic() + live.SYNC_INTERVAL
        time.sleep(0.01)
    kiln_blender._tick()
    sent = kiln_blender.session().edits_sent
    assert 1 <= sent <= 10, f"{sent} edits for one drag"
    kiln_blender.wait_converged(120)
    held = next(o for o in server_scene()["objects"] if o["name"] == "TallBox")
    assert held["transform"]["translation"] == pytest.approx(
        convert.object_transform(box.matrix_world)["translation"], abs=1e-6)


def test_binding_by_names_and_what_it_refuses(server):
    kiln_blender.connect(server.ws, TOKEN)
    kiln_blender.wait_converged(120)
    kiln_blender.disconnect()
    # The server has this scene now: binding by names needs no upload.
    kiln_blender.connect(server.ws, TOKEN, upload=False)
    kiln_blender.disconnect()
    bpy.data.objects["TallBox"].name = "Renamed"
    with pytest.raises(kiln_blender.KilnBlenderError, match="Renamed"):
        kiln_blender.connect(server.ws, TOKEN, upload=False)
    with pytest.raises(kiln_blender.KilnBlenderError, match="unauthorized"):
        kiln_blender.connect(server.ws, "not-the-token-of-this-server")


def test_the_built_extension_installs_and_registers(tmp_path):
    """build.sh makes the extension zip with its wheels; Blender installs and enables it
    (in a Blender of its own, with a home of its own)."""
    subprocess.run(["bash", str(ROOT / "clients" / "blender" / "build.sh")], check=True,
                   stdout=subprocess.DEVNULL)
    zips = sorted((ROOT / "clients" / "blender" / "dist").glob("kiln_blender-*.zip"))
    assert zips
    script = tmp_path / "install.py"
    script.write_text(
        "import bpy, sys\n"
        "bpy.ops.wm.read_factory_settings(use_empty=True)\n"
        f"r = bpy.ops.extensions.package_install_files(filepath={str(zips[-1])!r},"
        " repo='user_default', enable_on_install=True)\n"
        "assert r == {'FINISHED'}, r\n"
        "assert 'bl_ext.user_default.kiln_blender' in sys.modules\n"
        "assert hasattr(bpy.types.Scene, 'kiln') and hasattr(bpy.types, 'KILN_PT_panel')\n"
        "import bl_ext.user_default.kiln_blender.live as live\n"
        "import kiln_client, websockets\n"
        "print('installed', kiln_client.__file__)\n")
    env = dict(os.environ, HOME=str(tmp_path / "home"))
    r = subprocess.run([sys.executable, str(script)], env=env, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert "installed" in r.stdout
    # The bundled wheels went where Blender keeps extensions' packages.
    site = list((tmp_path / "home").glob("**/extensions/.local/lib/python3.*/site-packages"))
    assert site, "no extension site-packages"
    assert (site[0] / "kiln_client").is_dir() and (site[0] / "websockets").is_dir()


def test_the_panels_operators_connect_and_disconnect(server):
    k = bpy.context.scene.kiln
    k.url, k.token = server.ws, "not-the-token-of-this-server"
    # The operator reports the failure (headless, a report of an error raises it).
    with pytest.raises(RuntimeError, match="unauthorized"):
        bpy.ops.kiln.connect()
    k.token = TOKEN
    assert bpy.ops.kiln.connect() == {"FINISHED"}
    assert kiln_blender.session().state == "connected"
    k.show = True  # the property's update shows the lightmap on the materials
    mat = bpy.data.objects["ShortBox"].material_slots[0].material
    assert mat.node_tree.nodes.get("kiln emission") is not None
    assert bpy.ops.kiln.disconnect() == {"FINISHED"}
    with pytest.raises(kiln_blender.KilnBlenderError, match="not connected"):
        kiln_blender.sync()
