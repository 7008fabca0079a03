"""kiln_client against a real `kiln serve`: every frame encoding decodes to the server's
EXR, a forced gap resyncs, every message both ways meets proto/schema, errors keep the
connection, and the command line streams a log."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import SCHEMA_DIR
from kiln_client import Client, KilnError, decode_frame, upload_scene
from kiln_client.schema import SchemaError

MOVE = {"edit": "move_object", "object": "short_box",
        "transform": {"translation": [0.2, 0.3, 0.1], "rotation": [0.0, 0.2, 0.0, 0.98]}}


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 120))


@pytest.mark.parametrize("encoding,batch_bytes", [("f32", 0), ("f16", 0), ("rgbe", 0),
                                                  ("f32", 1 << 20)])
def test_every_encoding_decodes_to_the_servers_exr(server, encoding, batch_bytes):
    async def go():
        async with await Client.connect(server.url, "editor", server.token,
                                        schema_dir=SCHEMA_DIR) as c:
            await c.subscribe(encoding, batch_bytes=batch_bytes)
            await c.edit(MOVE)
            await c.wait_converged()
            return c.cache.pages[0].copy()

    got = run(go())
    want = server.page(0)
    assert got.shape == want.shape
    assert want.max() > 10.0
    if encoding == "f32":
        assert np.array_equal(got.view(np.uint32), want.view(np.uint32)), "f32 is bit for bit"
    elif encoding == "f16":
        # binary16: 11 bits of mantissa, after the tile's power-of-two scale.
        assert np.allclose(got, want, rtol=2.0 ** -10, atol=1e-6)
    else:
        # RGBE: about 1% of the brightest channel of each texel.
        brightest = want.max(axis=2, keepdims=True)
        assert np.all(np.abs(got - want) <= 0.01 * brightest + 1e-9)


def test_a_forced_gap_resyncs_to_the_servers_state(server):
    async def go():
        async with await Client.connect(server.url, "editor", server.token) as c:
            await c.subscribe("f32")
            await c.wait_converged()
            # Lose the first frame of the next group: the group no longer counts its frames.
            add = c.cache.add
            lost = []

            def lossy(frame):
                if not lost:
                    lost.append(frame)
                    return
                add(frame)
            c.cache.add = lossy
            await c.edit(MOVE)
            await c.wait_converged()
            return c.cache.pages[0].copy(), c.cache.gaps, c.resyncs, len(lost)

    got, gaps, resyncs, lost = run(go())
    # One resync, however many deltas were in flight before its snapshot.
    assert lost == 1 and gaps >= 1 and resyncs == 1
    want = server.page(0)
    assert np.array_equal(got.view(np.uint32), want.view(np.uint32))


def test_every_message_meets_the_schema_and_errors_keep_the_connection(server):
    async def go():
        async with await Client.connect(server.url, "editor", server.token,
                                        schema_dir=SCHEMA_DIR) as c:
            await c.subscribe("f16", tile_estimates=True)
            ack = await c.edit(MOVE)
            assert ack["type"] == "ack" and ack["epoch"] == 1
            ack = await c.edits([
                {"edit": "modify_light", "light": "ceiling_light",
                 "change": {"intensity": {"lumens": 1500}}},
                {"edit": "move_object", "object": 6, "transform": {"translation": [0.1, 0.3, 0.3]}},
            ])
            assert ack["epoch"] == 3
            with pytest.raises(KilnError) as e:
                await c.edit({"edit": "remove_object", "object": "no_such_box"})
            assert e.value.code == "unknown_id" and e.value.field == "edit.object"
            scene = await c.scene()
            assert [o["name"] for o in scene["objects"]][6] == "short_box"
            settings = await c.settings()
            assert settings["type"] == "settings"
            s = await c.wait_converged()
            assert s["epoch"] == 3
            # An open floor point reads lux; one under the moved box is refused, with why.
            probe = await c.probe([{"position": [0.6, 0, -0.6], "normal": [0, 1, 0]},
                                   {"position": [0.1, 0, 0.3], "normal": [0, 1, 0]}])
            assert probe["lux"][0][1] > 1.0
            assert probe["lux"][1] is None and probe["reasons"] == [None, "inside_geometry"]
            # A message that breaks the schema is refused before it is sent.
            with pytest.raises(SchemaError):
                await c.send({"type": "subscribe", "encoding": "jpeg"})
            # The connection still answers.
            assert (await c.request({"type": "ping"}))["type"] == "pong"

    run(go())


def test_malformed_frames_are_refused_with_the_problem_named():
    from kiln_client import FrameError

    for data, says in [(b"", "shorter"), (b"NOPE" + bytes(36), "magic"),
                       (b"KLTF\x02\x00" + bytes(34), "version")]:
        with pytest.raises(FrameError, match=says):
            decode_frame(data)


def test_a_message_of_several_frames_decodes_to_each_and_a_cut_one_is_refused():
    from kiln_client import FrameError, decode_frames
    from kiln_client.frames import HEADER

    def frame(tile_x, value):
        texels = np.full((2, 3, 3), value, dtype="<f4")
        header = HEADER.pack(b"KLTF", 1, 0, 0, 0, tile_x, 0, 64, 3, 2, 0, 7, 1.0,
                             texels.nbytes)
        return header + texels.tobytes()

    message = frame(0, 1.5) + frame(1, 2.5)
    frames = decode_frames(message)
    assert [(f.tile_x, float(f.texels[1, 2, 0])) for f in frames] == [(0, 1.5), (1, 2.5)]
    with pytest.raises(FrameError, match="past the message"):
        decode_frames(message[:-1])


def test_the_command_line_sends_a_log_and_watches(server, tmp_path):
    log = tmp_path / "edits.jsonl"
    log.write_text("# a session\n"
                   '{"edit":"move_object","object":6,"transform":{"translation":[0.0,0.3,0.2]}}\n'
                   '{"edit":"modify_light","light":0,"change":{"intensity":{"lumens":2500}}}\n')
    py = [sys.executable, "-m", "kiln_client"]
    cwd = Path(__file__).resolve().parents[1]
    r = subprocess.run(py + ["send", server.url, str(log), "--token", server.token],
                       capture_output=True, text=True, timeout=120, cwd=cwd)
    assert r.returncode == 0, r.stderr
    assert "converged at epoch 2" in r.stdout
    log.write_text('{"edit":"remove_object","object":99}\n')
    r = subprocess.run(py + ["send", server.url, str(log), "--token", server.token],
                       capture_output=True, text=True, timeout=120, cwd=cwd)
    assert r.returncode == 3 and "rejected: unknown_id" in r.stderr
    r = subprocess.run(py + ["watch", server.url, "--seconds", "1"],
                       capture_output=True, text=True, timeout=60, cwd=cwd)
    assert r.returncode == 0, r.stderr
    assert "converged" in r.stdout


def test_a_drag_reaches_the_server_as_a_few_edits_ending_on_the_last_transform(server):
    """Sixty transform updates in one second (a drag at 60 Hz) reach the server as at most
    ten edits, and the object ends where the drag ended."""
    async def go():
        async with await Client.connect(server.url, "editor", server.token,
                                        schema_dir=SCHEMA_DIR) as c:
            last = None
            loop = asyncio.get_running_loop()
            t0 = loop.time()
            for i in range(60):
                last = {"translation": [-0.3 + 0.01 * i, 0.3, 0.2]}
                await c.move("short_box", last)
                # Paced by the clock: sixty updates over one second.
                await asyncio.sleep(max(0.0, t0 + (i + 1) / 60 - loop.time()))
            took = loop.time() - t0
            ack = await c.flush_moves()
            if ack is None:
                # The last update went out on its own; wait for the timer's batch.
                await asyncio.sleep(c.move_interval * 2)
            await c.wait_converged()
            scene = await c.scene()
            return last, scene, c._moves.batches, took, c.move_interval

    last, scene, batches, took, interval = run(go())
    # At most one batch per interval (and the first at once): ten for a one-second drag. A
    # machine too loaded to keep the drag to a second gets the same rate over a longer drag.
    assert batches <= 1 + int(max(took, 1.0) / interval) + 1, f"{batches} edits in {took:.2f} s"
    if took <= 1.05:
        assert batches <= 10, f"{batches} edits for 60 updates in {took:.2f} s"
    health = json.loads(server.get("/healthz"))
    assert health["accepted_epoch"] == batches, "each batch is one edit's epoch"
    box = next(o for o in scene["objects"] if o["name"] == "short_box")
    assert box["transform"]["translation"] == last["translation"]


def test_pages_follow_an_added_object_and_an_uploaded_scene(server):
    """A subscription to every page takes the pages the atlas gains and a new scene's:
    `pages` reshapes the cache, and the rebuilt pages equal the server's EXR bit for bit.
    An upload without the token is refused with the server's code."""

    glb = (Path(__file__).resolve().parents[3] / "tests" / "data" / "room_spots.glb").read_bytes()

    async def go():
        async with await Client.connect(server.url, "editor", server.token,
                                        schema_dir=SCHEMA_DIR) as c:
            await c.subscribe("f32")
            await c.wait_converged()
            before = [p.shape for p in c.cache.pages]
            # A plate wider than any gap on the cornell's page: a new page.
            await c.edit({"edit": "add_object", "name": "plate", "mesh": "short_box",
                          "materials": ["white"], "transform": {
                              "translation": [0.0, 0.02, 0.0], "scale": [2.8, 0.05, 2.8]}})
            await c.wait_converged()
            grown = [p.copy() for p in c.cache.pages]
            reply = await c.upload(glb, "room.glb")
            await c.wait_converged()
            return before, grown, [p.copy() for p in c.cache.pages], reply

    before, grown, room, reply = run(go())
    with pytest.raises(KilnError, match="unauthorized"):
        upload_scene(server.url, "wrong-token-0123456789", glb)
    assert len(grown) > len(before)
    assert [(p["height"], p["width"]) for p in reply["pages"]] == [p.shape[:2] for p in room]
    for i, page in enumerate(room):
        want = server.page(i)
        assert np.array_equal(page.view(np.uint32), want.view(np.uint32)), f"page {i}"
