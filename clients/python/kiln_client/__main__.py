"""`python -m kiln_client watch URL` prints progress and the error estimate of every state;
`python -m kiln_client send URL LOG.jsonl --token T` streams an edit log (one JSON edit per
line, `#` comments; a kiln journal's edits.jsonl works) and waits until converged."""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time

from .client import Client, KilnError


def _state_line(s: dict, t0: float) -> str:
    e = s["estimate"]
    return (f"{time.monotonic() - t0:8.3f} s  seq {s['seq']:>6}  epoch {s['epoch']:>5}  "
            f"rms {e['rms_lux']:.4g} lx  pending {e['pending_updates']:>5}  "
            f"{'converged' if e['converged'] else ''}")


async def watch(url: str, duration: float | None) -> int:
    async with await Client.connect(url, "viewer") as c:
        await c.subscribe("rgbe", pages=[0], region={"x": 0, "y": 0, "width": 1, "height": 1})
        t0 = time.monotonic()
        last = None
        while duration is None or time.monotonic() - t0 < duration:
            try:
                s = await c.wait_state(lambda s: s is not last, timeout=1.0)
            except asyncio.TimeoutError:
                continue
            last = s
            print(_state_line(s, t0), flush=True)
    return 0


async def send(url: str, token: str, log: str, timeout: float) -> int:
    edits = []
    with open(log, encoding="utf-8") as f:
        for n, line in enumerate(f, 1):
            line = line.strip()
            if line and not line.startswith("#"):
                try:
                    edits.append((n, json.loads(line)))
                except json.JSONDecodeError as e:
                    print(f"{log}:{n}: not JSON: {e}", file=sys.stderr)
                    return 2
    rejected = 0
    async with await Client.connect(url, "editor", token) as c:
        for n, edit in edits:
            try:
                ack = await c.edit(edit)
                print(f"{log}:{n}: epoch {ack['epoch']}", flush=True)
            except KilnError as e:
                rejected += 1
                print(f"{log}:{n}: rejected: {e}", file=sys.stderr)
        s = await c.wait_converged(timeout)
        print(f"converged at epoch {s['epoch']} (seq {s['seq']})", flush=True)
    return 3 if rejected else 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m kiln_client")
    sub = p.add_subparsers(dest="command", required=True)
    w = sub.add_parser("watch", help="print every state's error estimate")
    w.add_argument("url")
    w.add_argument("--seconds", type=float, default=None, help="stop after this long")
    s = sub.add_parser("send", help="stream an edit log, then wait until converged")
    s.add_argument("url")
    s.add_argument("log")
    s.add_argument("--token", required=True)
    s.add_argument("--timeout", type=float, default=600.0)
    a = p.parse_args(argv)
    try:
        if a.command == "watch":
            return asyncio.run(watch(a.url, a.seconds))
        return asyncio.run(send(a.url, a.token, a.log, a.timeout))
    except (OSError, KilnError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
