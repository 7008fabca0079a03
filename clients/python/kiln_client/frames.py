"""Binary tile frames (proto/tile-frame.md): the 40-byte header and the texels, decoded to
float32 lux."""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

MAGIC = b"KLTF"
HEADER = struct.Struct("<4sHBBIHHHHHHQfI")
assert HEADER.size == 40

ENCODINGS = {0: "f32", 1: "f16", 2: "rgbe"}
BYTES_PER_TEXEL = {0: 12, 1: 6, 2: 4}


class FrameError(ValueError):
    """A binary frame that is not a tile frame of protocol 1."""


@dataclass
class Frame:
    encoding: str
    snapshot: bool
    page: int
    tile_x: int
    tile_y: int
    tile_size: int
    width: int
    height: int
    seq: int
    scale: float
    #: (height, width, 3) float32, lux.
    texels: np.ndarray

    @property
    def x(self) -> int:
        """The tile's first texel column on its page."""
        return self.tile_x * self.tile_size

    @property
    def y(self) -> int:
        """The tile's first texel row on its page."""
        return self.tile_y * self.tile_size


def decode_rgbe(raw: np.ndarray) -> np.ndarray:
    """Radiance shared exponent: e = 0 is black, else (c + 0.5) * 2^(e - 136)."""
    raw = raw.astype(np.int32)
    e = raw[..., 3]
    scale = np.where(e == 0, 0.0, np.ldexp(1.0, e - 136)).astype(np.float64)
    rgb = (raw[..., :3].astype(np.float64) + 0.5) * scale[..., None]
    return rgb.astype(np.float32)


def decode_frame(data: bytes) -> Frame:
    """Decodes one binary websocket frame; raises FrameError naming what is wrong."""
    if len(data) < HEADER.size:
        raise FrameError(f"{len(data)} bytes: shorter than the 40-byte header")
    (magic, version, encoding, flags, page, tile_x, tile_y, tile_size, width, height,
     _reserved, seq, scale, payload_len) = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise FrameError(f"magic {magic!r} is not {MAGIC!r}")
    if version != 1:
        raise FrameError(f"version {version} is not 1")
    if encoding not in ENCODINGS:
        raise FrameError(f"encoding {encoding} is not 0, 1 or 2")
    want = width * height * BYTES_PER_TEXEL[encoding]
    if payload_len != want or len(data) - HEADER.size != want:
        raise FrameError(
            f"payload of {len(data) - HEADER.size} bytes (header says {payload_len}) "
            f"for {width}x{height} texels of {ENCODINGS[encoding]} ({want} bytes)")
    payload = memoryview(data)[HEADER.size:]
    if encoding == 0:
        texels = np.frombuffer(payload, dtype="<f4").reshape(height, width, 3).copy()
    elif encoding == 1:
        texels = np.frombuffer(payload, dtype="<f2").reshape(height, width, 3).astype(np.float32)
        texels *= np.float32(scale)
    else:
        texels = decode_rgbe(np.frombuffer(payload, dtype=np.uint8).reshape(height, width, 4))
    return Frame(ENCODINGS[encoding], bool(flags & 1), page, tile_x, tile_y, tile_size, width,
                 height, seq, scale, texels)


def decode_frames(data: bytes) -> list[Frame]:
    """Decodes one binary websocket message: one frame, or (a subscription with
    `batch_bytes`) several back to back, each read by its header's payload length; raises
    FrameError naming what is wrong."""
    frames = []
    offset = 0
    view = memoryview(data)
    while offset < len(data):
        if len(data) - offset < HEADER.size:
            raise FrameError(f"{len(data) - offset} bytes at {offset}: shorter than a header")
        payload_len = HEADER.unpack_from(data, offset)[-1]
        end = offset + HEADER.size + payload_len
        if end > len(data):
            raise FrameError(f"a frame at {offset} runs {end - len(data)} bytes past the message")
        frames.append(decode_frame(bytes(view[offset:end])))
        offset = end
    return frames
