"""A real `kiln serve` for the client's tests: the binary the Rust build made (KILN_BIN, or
target/debug/kiln, else target/release/kiln), on the cornell demo at small settings, with an
editor token, on a free loopback port."""

from __future__ import annotations

import os
import subprocess
import tempfile
from pathlib import Path
from urllib.request import urlopen

import pytest

ROOT = Path(__file__).resolve().parents[3]
SCHEMA_DIR = ROOT / "proto" / "schema"
TOKEN = "python-client-test-token-0123"


def kiln_binary() -> Path:
    if "KILN_BIN" in os.environ:
        return Path(os.environ["KILN_BIN"])
    for profile in ("debug", "release"):
        p = ROOT / "target" / profile / "kiln"
        if p.exists():
            return p
    pytest.fail("no kiln binary: build it with `cargo build` (or set KILN_BIN)")


class Server:
    def __init__(self, *extra: str):
        self.dir = tempfile.TemporaryDirectory(prefix="kiln-py-")
        token_file = Path(self.dir.name) / "token"
        token_file.write_text(TOKEN)
        self.proc = subprocess.Popen(
            [str(kiln_binary()), "serve", "--demo", "cornell", "--listen", "127.0.0.1:0",
             "--device", "cpu", "--paths", "2000", "--budget", "48", "--texel-density", "4",
             "--step-updates", "4", "--token-file", str(token_file), *extra],
            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        line = self.proc.stdout.readline().strip()
        assert line.startswith("listening on http://"), line
        self.url = line[len("listening on "):]
        self.token = TOKEN

    def get(self, path: str) -> bytes:
        with urlopen(self.url + path, timeout=30) as r:
            return r.read()

    def page(self, page: int = 0):
        """The server's page as `GET /lightmap/{page}.exr` serves it, read with OpenEXR."""
        import OpenEXR

        path = Path(self.dir.name) / f"page{page}.exr"
        path.write_bytes(self.get(f"/lightmap/{page}.exr"))
        with OpenEXR.File(str(path)) as f:
            return f.channels()["RGB"].pixels.copy()

    def stop(self):
        self.proc.kill()
        self.proc.wait()
        self.dir.cleanup()


@pytest.fixture
def server():
    s = Server()
    yield s
    s.stop()
