"""kiln_client: a Python client of the kiln bake server.

    async with await Client.connect("http://127.0.0.1:7878", "editor", token) as c:
        await c.subscribe("f16")
        await c.edit({"edit": "move_object", "object": "short_box",
                      "transform": {"translation": [0.1, 0.3, 0.2]}})
        await c.wait_converged()
        page0 = c.cache.pages[0]          # numpy (height, width, 3) float32, lux
        await c.upload(open("scene.glb", "rb").read())   # the server bakes this scene now
"""

from .client import Client, KilnError, http_url, upload_scene, ws_url
from .frames import Frame, FrameError, decode_frame, decode_frames
from .pages import PageCache

__all__ = ["Client", "KilnError", "http_url", "upload_scene", "ws_url", "Frame", "FrameError", "decode_frame", "decode_frames", "PageCache"]
