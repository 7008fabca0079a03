"""An asyncio client of the kiln bake server (proto/README.md): hello, edits with their acks,
subscriptions rebuilt into numpy pages with gap resync, probes, the scene, and waiting until
the lightmap has converged."""

from __future__ import annotations

import asyncio
import itertools
import json
from pathlib import Path
from typing import Any

from websockets.asyncio.client import connect as ws_connect
from websockets.exceptions import ConnectionClosed

from .frames import decode_frames
from .pages import PageCache


class KilnError(Exception):
    """An `error` reply: its `code`, `field` (when the server names one) and `message`."""

    def __init__(self, reply: dict):
        self.code = reply.get("code")
        self.field = reply.get("field")
        self.message = reply.get("message", "")
        self.reply = reply
        where = f" ({self.field})" if self.field else ""
        super().__init__(f"{self.code}{where}: {self.message}")


def ws_url(url: str) -> str:
    """`http://host:port` (as `kiln serve` prints it) or `ws://host:port[/ws]` → the
    websocket URL."""
    if url.startswith("http://"):
        url = "ws://" + url[len("http://"):]
    elif url.startswith("https://"):
        url = "wss://" + url[len("https://"):]
    url = url.rstrip("/")
    return url if url.endswith("/ws") else url + "/ws"


def http_url(url: str) -> str:
    """The server's HTTP root (`http://host:port`) for any URL `ws_url` takes."""
    u = ws_url(url)[: -len("/ws")]
    return "http" + u[len("ws"):]


def upload_scene(url: str, token: str, glb: bytes, name: str = "scene.glb",
                 timeout: float = 600.0) -> dict:
    """`PUT /scene`: the server serves this GLB from now on (its journal starts over from
    it). Returns the reply (`epoch` 0, object and light counts, pages, warnings); raises
    KilnError with the server's code and message when it refuses."""
    from urllib.error import HTTPError
    from urllib.parse import quote
    from urllib.request import Request, urlopen

    req = Request(f"{http_url(url)}/scene?name={quote(name)}", data=glb, method="PUT",
                  headers={"Authorization": f"Bearer {token}"})
    try:
        with urlopen(req, timeout=timeout) as r:
            return json.loads(r.read())
    except HTTPError as e:
        try:
            body = json.loads(e.read())
        except ValueError:
            body = {"code": "internal", "message": f"HTTP {e.code}"}
        raise KilnError(body) from None


class Client:
    """One websocket connection. Use `await Client.connect(url, role, token)`."""

    def __init__(self, ws, schemas=None):
        self.ws = ws
        self.schemas = schemas
        self.welcome: dict = {}
        #: The rebuilt pages of the current subscription (None before `subscribe`).
        self.cache: PageCache | None = None
        #: The last `snapshot` or `update` message (its `estimate`, `epoch`, `seq`).
        self.last_state: dict | None = None
        #: The epoch of the last acknowledged edit.
        self.acked_epoch = 0
        self.min_seq = 0  # the first publication wait_converged accepts (an upload's)
        self.resyncs = 0
        # A resync is asked for and its snapshot has not come: later gaps (the deltas in
        # flight meanwhile) ask for no other.
        self._resync_pending = False
        self._moves = MoveCoalescer(self)
        self._ids = itertools.count(1)
        self._pending: dict[Any, asyncio.Future] = {}
        self._state_changed = asyncio.Condition()
        self._reader = asyncio.get_running_loop().create_task(self._read())

    @classmethod
    async def connect(cls, url: str, role: str = "viewer", token: str | None = None,
                      client: str = "kiln_client", schema_dir: str | Path | None = None,
                      max_size: int = 64 << 20) -> "Client":
        """Connects and says hello. An editor over 1 MiB messages sends its token on the
        upgrade too. `schema_dir` (proto/schema) checks every message both ways."""
        schemas = None
        if schema_dir is not None:
            from .schema import Schemas
            schemas = Schemas(schema_dir)
        headers = {"Authorization": f"Bearer {token}"} if token else None
        ws = await ws_connect(ws_url(url), additional_headers=headers, max_size=max_size)
        c = cls(ws, schemas)
        hello = {"type": "hello", "protocol": [1], "role": role, "client": client}
        if token is not None:
            hello["token"] = token
        c.welcome = await c.request(hello)
        c.acked_epoch = c.welcome["epoch"]
        c.url, c.token = url, token
        return c

    async def upload(self, glb: bytes, name: str = "scene.glb") -> dict:
        """Uploads a scene (`upload_scene`) with this editor's token; `wait_converged` then
        waits for the new scene, whose epochs start again at 0."""
        reply = await asyncio.to_thread(upload_scene, self.url, self.token, glb, name)
        self.acked_epoch = reply["epoch"]
        # Epochs start again at 0, so the old scene's states would pass for the new one's:
        # only states from the upload's publication on count.
        self.min_seq = reply["seq"]
        return reply

    async def close(self) -> None:
        self._reader.cancel()
        await self.ws.close()

    async def __aenter__(self):
        return self

    async def __aexit__(self, *exc):
        await self.close()

    async def send(self, message: dict) -> None:
        if self.schemas:
            self.schemas.sent(message)
        await self.ws.send(json.dumps(message))

    async def request(self, message: dict) -> dict:
        """Sends a message with a fresh id and returns its reply; an `error` reply raises
        KilnError."""
        message = dict(message)
        message["id"] = next(self._ids)
        future = asyncio.get_running_loop().create_future()
        self._pending[message["id"]] = future
        await self.send(message)
        reply = await future
        if reply.get("type") == "error":
            raise KilnError(reply)
        return reply

    async def edit(self, edit: dict) -> dict:
        """One scene edit (`common.json#/$defs/edit`); returns its `ack`."""
        ack = await self.request({"type": "edit", "edit": edit})
        self.acked_epoch = max(self.acked_epoch, ack["epoch"])
        return ack

    async def edits(self, edits: list[dict]) -> dict:
        """A batch, applied all or nothing; returns its `ack`."""
        ack = await self.request({"type": "edits", "edits": edits})
        self.acked_epoch = max(self.acked_epoch, ack["epoch"])
        return ack

    async def move(self, obj, transform: dict) -> None:
        """Moves an object (id or name) as a drag does: the latest transform per object is
        sent at most every `move_interval` seconds (0.125 by default), as one batch, so sixty
        updates in a second reach the server as at most ten edits, ending on the last
        transform. `flush_moves` sends
        what is waiting now."""
        await self._moves.move(obj, transform)

    @property
    def move_interval(self) -> float:
        return self._moves.interval

    @move_interval.setter
    def move_interval(self, seconds: float) -> None:
        self._moves.interval = seconds

    async def flush_moves(self) -> dict | None:
        """Sends the waiting moves now; returns their `ack` (None if none waited)."""
        return await self._moves.flush()

    async def subscribe(self, encoding: str = "f32", pages: list[int] | None = None,
                        region: dict | None = None, tile_estimates: bool = False,
                        batch_bytes: int = 0) -> dict:
        """Subscribes; the pages in `self.cache` follow the server from the snapshot on.
        `batch_bytes` asks for frames packed into messages of up to that many bytes (fewer,
        larger websocket messages for large pages; proto/tile-frame.md)."""
        self.cache = PageCache(self.welcome["pages"])
        message: dict = {"type": "subscribe", "encoding": encoding,
                         "tile_estimates": tile_estimates}
        if batch_bytes:
            message["batch_bytes"] = batch_bytes
        if pages is not None:
            message["pages"] = pages
        if region is not None:
            message["region"] = region
        reply = await self.request(message)
        await self.wait_state(lambda s: True)
        return reply

    async def probe(self, points: list[dict], source: str = "lights") -> dict:
        """Lux at points ({"position": [x, y, z], "normal": [x, y, z]})."""
        return await self.request({"type": "probe", "points": points, "source": source})

    async def scene(self) -> dict:
        return await self.request({"type": "scene"})

    async def settings(self, **changes) -> dict:
        return await self.request({"type": "settings", **changes})

    async def wait_state(self, done, timeout: float | None = None) -> dict:
        """Waits for a closing `snapshot` or `update` for which `done(message)` holds."""
        async def wait():
            async with self._state_changed:
                await self._state_changed.wait_for(
                    lambda: self.last_state is not None and done(self.last_state))
                return self.last_state
        return await asyncio.wait_for(wait(), timeout)

    async def wait_converged(self, timeout: float | None = 60.0) -> dict:
        """Waits until the lightmap equals a fresh bake of the scene with every edit this
        client had acknowledged; returns that state's message. Subscribes to one texel when
        there is no subscription (the estimate travels with the tile groups)."""
        if self.cache is None:
            await self.subscribe("rgbe", pages=[0], region={"x": 0, "y": 0, "width": 1, "height": 1})
        epoch, seq = self.acked_epoch, self.min_seq
        return await self.wait_state(
            lambda s: s["estimate"]["converged"] and s["epoch"] >= epoch and s["seq"] >= seq,
            timeout)

    async def _read(self) -> None:
        try:
            async for raw in self.ws:
                if isinstance(raw, bytes):
                    if self.cache is not None:
                        for frame in decode_frames(raw):
                            self.cache.add(frame)
                    continue
                message = json.loads(raw)
                if self.schemas:
                    self.schemas.received(message)
                kind = message.get("type")
                if kind in ("snapshot", "update"):
                    await self._closed(message)
                elif kind == "pages":
                    self.welcome["pages"] = message["pages"]
                    if self.cache is not None:
                        self.cache.reshape(message["pages"])
                elif message.get("id") in self._pending:
                    self._pending.pop(message["id"]).set_result(message)
        except ConnectionClosed:
            pass
        finally:
            for f in self._pending.values():
                if not f.done():
                    f.set_exception(ConnectionError("the server closed the connection"))

    async def _closed(self, message: dict) -> None:
        if self.cache is not None and not self.cache.close(message):
            # A gap: the pages stay at their last whole state until the new snapshot.
            if not self._resync_pending:
                self._resync_pending = True
                self.resyncs += 1
                await self.send({"type": "resync"})
            return
        if message["type"] == "snapshot":
            self._resync_pending = False
        async with self._state_changed:
            self.last_state = message
            self._state_changed.notify_all()


class MoveCoalescer:
    """The latest transform per object, sent as one `edits` batch at most every `interval`
    seconds (a DCC drag sends updates at its frame rate; the server needs the last one)."""

    def __init__(self, client: Client, interval: float = 0.125):
        self.client = client
        self.interval = interval
        self.waiting: dict = {}
        self.last_sent = float("-inf")
        self.timer: asyncio.Task | None = None
        self.batches = 0

    async def move(self, obj, transform: dict) -> None:
        # Keyed by what the caller names the object with; a later move replaces it.
        self.waiting[obj] = transform
        now = asyncio.get_running_loop().time()
        if now - self.last_sent >= self.interval:
            await self.flush()
        elif self.timer is None or self.timer.done():
            delay = self.interval - (now - self.last_sent)
            self.timer = asyncio.get_running_loop().create_task(self._later(delay))

    async def _later(self, delay: float) -> None:
        await asyncio.sleep(delay)
        await self.flush()

    async def flush(self) -> dict | None:
        if not self.waiting:
            return None
        edits = [{"edit": "move_object", "object": o, "transform": t}
                 for o, t in self.waiting.items()]
        self.waiting = {}
        self.last_sent = asyncio.get_running_loop().time()
        self.batches += 1
        return await self.client.edits(edits)
