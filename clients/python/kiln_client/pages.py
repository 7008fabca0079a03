"""The lightmap pages a subscription rebuilds: frames applied into numpy arrays, each group
closed by its `snapshot` or `update`, gaps detected (proto/tile-frame.md, "Frames in a
stream")."""

from __future__ import annotations

import numpy as np

from .frames import Frame


class PageCache:
    """Pages as (height, width, 3) float32 arrays of lux, at state `seq` once a group closes.

    A group is applied as a whole: its frames are held until the closing message, so the
    pages never show half a state. `close` says whether the group was whole (`base` was this
    cache's state and the frame count matches); when it was not, the caller resyncs.
    """

    def __init__(self, pages: list[dict]):
        self.pages = [np.zeros((p["height"], p["width"], 3), dtype=np.float32) for p in pages]
        self.seq: int | None = None
        self.pending: list[Frame] = []
        self.gaps = 0

    def reshape(self, pages: list[dict]) -> None:
        """Takes a `pages` message: the pages changed (the atlas gained some, or a scene was
        uploaded). Pages of the same size keep their texels, the rest start at zero; the
        frames that follow fill them."""
        del self.pages[len(pages):]
        for i, p in enumerate(pages):
            shape = (p["height"], p["width"], 3)
            if i < len(self.pages) and self.pages[i].shape == shape:
                continue
            fresh = np.zeros(shape, dtype=np.float32)
            if i < len(self.pages):
                self.pages[i] = fresh
            else:
                self.pages.append(fresh)

    def add(self, frame: Frame) -> None:
        self.pending.append(frame)

    def close(self, message: dict) -> bool:
        """Applies the held frames at the closing `snapshot` or `update`; False on a gap (the
        frames are dropped and the pages stay at their last whole state)."""
        frames, self.pending = self.pending, []
        whole = len(frames) == message["frames"] and all(f.seq == message["seq"] for f in frames)
        if message["type"] == "update":
            whole = whole and self.seq is not None and message["base"] == self.seq
        if not whole:
            self.gaps += 1
            return False
        for f in frames:
            page = self.pages[f.page]
            page[f.y:f.y + f.height, f.x:f.x + f.width] = f.texels
        self.seq = message["seq"]
        return True
