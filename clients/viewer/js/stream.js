// The websocket session with a kiln server (proto/README.md, proto/tile-frame.md): hello,
// an RGBE subscription to every page, whole states assembled from tile frames (a gap asks
// for a snapshot), and requests that resolve with their replies.

const HEADER_BYTES = 40;
const RGBE = 2;

// Frames packed into one binary message of at most this many bytes: a thousand 16 KiB
// messages a state cost a browser far more than a few large ones.
const BATCH_BYTES = 1 << 20;

// The frames of one binary message (back to back), with the header fields the viewer uses;
// each payload stays a view into the message's buffer, so a tile reaches its texture
// without being copied or decoded in script. Null where the bytes are not whole frames.
export function parseFrames(buf) {
  const v = new DataView(buf);
  const frames = [];
  for (let o = 0; o < buf.byteLength;) {
    if (buf.byteLength - o < HEADER_BYTES) return null;
    if (v.getUint32(o, false) !== 0x4b4c5446 || v.getUint16(o + 4, true) !== 1) return null;
    const length = v.getUint32(o + 36, true), size = v.getUint16(o + 16, true);
    if (o + HEADER_BYTES + length > buf.byteLength) return null;
    frames.push({
      encoding: v.getUint8(o + 6),
      snapshot: (v.getUint8(o + 7) & 1) === 1,
      page: v.getUint32(o + 8, true),
      x0: v.getUint16(o + 12, true) * size,
      y0: v.getUint16(o + 14, true) * size,
      width: v.getUint16(o + 18, true),
      height: v.getUint16(o + 20, true),
      seq: Number(v.getBigUint64(o + 24, true)),
      texels: new Uint8Array(buf, o + HEADER_BYTES, length),
    });
    o += HEADER_BYTES + length;
  }
  return frames;
}

export class Stream {
  // `on`: welcome(m), pages(m), state(m, frames), scene(m), closed(), log(text).
  constructor(on) {
    this.on = on;
    this.ws = null;
    this.token = null;
    this.role = "viewer";
    this.at = null; // the state the client holds, or null before a snapshot / after a gap
    this.frames = []; // frames of the state being received
    this.nextId = 1;
    this.waiting = new Map(); // request id -> {resolve, reject}
    // scriptMs: time spent handling messages (state application included), in all.
    this.stats = { frames: 0, bytes: 0, states: 0, resyncs: 0, skipped: 0, arrivals: [], scriptMs: 0 };
  }

  connect(token) {
    if (this.ws) { this.ws.onclose = null; this.ws.close(); }
    this.token = token || null;
    const scheme = location.protocol === "https:" ? "wss" : "ws";
    const ws = new WebSocket(`${scheme}://${location.host}/ws`);
    ws.binaryType = "arraybuffer";
    this.ws = ws;
    this.at = null;
    this.frames = [];
    ws.onopen = () => {
      const hello = { type: "hello", id: "hello", protocol: [1], role: this.token ? "editor" : "viewer",
                      client: "kiln web viewer" };
      if (this.token) hello.token = this.token;
      this.send(hello);
    };
    ws.onclose = () => {
      for (const w of this.waiting.values()) w.reject(new Error("connection closed"));
      this.waiting.clear();
      this.on.closed();
      setTimeout(() => this.connect(this.token), 1000);
    };
    ws.onmessage = (ev) => {
      const t0 = performance.now();
      if (typeof ev.data !== "string") this.onFrames(ev.data);
      else this.onMessage(JSON.parse(ev.data));
      this.stats.scriptMs += performance.now() - t0;
    };
  }

  send(m) {
    if (this.ws && this.ws.readyState === WebSocket.OPEN) this.ws.send(JSON.stringify(m));
  }

  // Sends `m` with a fresh id; resolves with the reply carrying it (an `error` rejects).
  request(m) {
    const id = `r${this.nextId++}`;
    return new Promise((resolve, reject) => {
      this.waiting.set(id, { resolve, reject });
      this.send({ ...m, id });
    });
  }

  onFrames(buf) {
    const frames = parseFrames(buf);
    this.stats.bytes += buf.byteLength;
    if (!frames || frames.some((f) => f.encoding !== RGBE || f.width * f.height * 4 !== f.texels.length)) {
      // The state it belongs to will not count whole, and a resync follows.
      this.on.log("a binary message that is not RGBE kiln tile frames");
      return;
    }
    this.stats.frames += frames.length;
    for (const f of frames) this.frames.push(f);
  }

  onMessage(m) {
    const waiter = m.id !== undefined && this.waiting.get(m.id);
    if (waiter) {
      this.waiting.delete(m.id);
      if (m.type === "error") waiter.reject(Object.assign(new Error(m.message), { code: m.code, field: m.field }));
      else waiter.resolve(m);
      if (m.type !== "scene") return;
    }
    switch (m.type) {
      case "welcome":
        this.role = m.role;
        this.on.welcome(m);
        this.send({ type: "subscribe", id: "subscribe", encoding: "rgbe", tile_estimates: true, batch_bytes: BATCH_BYTES });
        break;
      case "pages": this.on.pages(m); break;
      case "snapshot": case "update": this.closeState(m); break;
      case "scene": this.on.scene(m); break;
      case "error":
        this.on.log(`error ${m.code}${m.field ? ` (${m.field})` : ""}: ${m.message}`);
        // A refused token: carry on as a viewer.
        if (m.id === "hello" && this.token) this.connect(null);
        break;
    }
  }

  // A state is whole when it has all its frames and, for a delta, follows the state held.
  closeState(m) {
    const frames = this.frames;
    this.frames = [];
    const whole = frames.length === m.frames &&
      (m.type === "snapshot" || (this.at !== null && m.base === this.at));
    if (!whole) {
      if (this.at !== null) this.stats.resyncs++;
      this.at = null;
      this.send({ type: "resync", id: "resync" });
      return;
    }
    // A delta over several publications: the server folded the ones this client was too
    // slow to take (a slow subscriber skips states, it never gets a backlog).
    if (m.type === "update") this.stats.skipped += m.seq - m.base - 1;
    this.at = m.seq;
    this.stats.states++;
    const now = performance.now() / 1000;
    this.stats.arrivals.push(now);
    while (this.stats.arrivals.length && this.stats.arrivals[0] < now - 2) this.stats.arrivals.shift();
    this.on.state(m, frames);
  }

  // Whole states a second, over the last two seconds.
  rate() {
    const now = performance.now() / 1000;
    return this.stats.arrivals.filter((t) => t >= now - 2).length / 2;
  }
}
