// kiln web viewer: subscribes to every lightmap page in RGBE, rebuilds the pages from the
// snapshot and deltas (resyncing after a gap), tone-maps them onto canvases, and shows the
// server's error estimates. With the editor token it can also send a few edits.
"use strict";

const $ = (id) => document.getElementById(id);
// Script errors show in the edit log too: a viewer that silently stops is worse.
window.addEventListener("error", (e) => log(`viewer error: ${e.message}`));
const state = {
  ws: null, pages: [], tileSize: 64, at: null, framesSince: 0, gaps: 0,
  frames: 0, bytes: 0, exposure: -4, history: [], tileErrors: [], role: "viewer",
  // The light's intensity before "dim" (restored by the next click), or null.
  scene: null, undim: null, nextId: 1, arrivals: [],
};

function decodeRgbe(r, g, b, e) {
  if (e === 0) return [0, 0, 0];
  const f = Math.pow(2, e - 136);
  return [(r + 0.5) * f, (g + 0.5) * f, (b + 0.5) * f];
}

function f16(h) {
  const s = h & 0x8000 ? -1 : 1, e = (h >> 10) & 0x1f, m = h & 0x3ff;
  if (e === 0) return s * Math.pow(2, -14) * (m / 1024);
  if (e === 31) return m ? NaN : s * Infinity;
  return s * Math.pow(2, e - 15) * (1 + m / 1024);
}

// Decodes one binary tile frame (proto/tile-frame.md) into the page's float buffer.
function onFrame(buf) {
  const v = new DataView(buf);
  const magic = String.fromCharCode(v.getUint8(0), v.getUint8(1), v.getUint8(2), v.getUint8(3));
  if (magic !== "KLTF" || v.getUint16(4, true) !== 1) { console.warn("not a kiln tile frame"); return; }
  const enc = v.getUint8(6), page = v.getUint32(8, true);
  const tx = v.getUint16(12, true), ty = v.getUint16(14, true), size = v.getUint16(16, true);
  const w = v.getUint16(18, true), h = v.getUint16(20, true), scale = v.getFloat32(32, true);
  const p = state.pages[page];
  if (!p) return;
  const x0 = tx * size, y0 = ty * size;
  let o = 40;
  for (let y = 0; y < h; y++) {
    for (let x = 0; x < w; x++) {
      let c;
      if (enc === 0) { c = [v.getFloat32(o, true), v.getFloat32(o + 4, true), v.getFloat32(o + 8, true)]; o += 12; }
      else if (enc === 1) { c = [f16(v.getUint16(o, true)) * scale, f16(v.getUint16(o + 2, true)) * scale, f16(v.getUint16(o + 4, true)) * scale]; o += 6; }
      else { c = decodeRgbe(v.getUint8(o), v.getUint8(o + 1), v.getUint8(o + 2), v.getUint8(o + 3)); o += 4; }
      const i = ((y0 + y) * p.width + x0 + x) * 3;
      p.lux[i] = c[0]; p.lux[i + 1] = c[1]; p.lux[i + 2] = c[2];
    }
  }
  p.dirty.push([x0, y0, w, h]);
  state.frames++; state.bytes += buf.byteLength; state.framesSince++;
}

const srgb = (x) => {
  x = Math.min(Math.max(x, 0), 1);
  return 255 * (x <= 0.0031308 ? 12.92 * x : 1.055 * Math.pow(x, 1 / 2.4) - 0.055);
};

function paint(p, rect) {
  const [x0, y0, w, h] = rect;
  const img = p.ctx.createImageData(w, h);
  const k = Math.pow(2, state.exposure);
  for (let y = 0; y < h; y++) {
    for (let x = 0; x < w; x++) {
      const i = ((y0 + y) * p.width + x0 + x) * 3, j = (y * w + x) * 4;
      // Reinhard on exposure-scaled lux, then sRGB.
      for (let c = 0; c < 3; c++) { const e = p.lux[i + c] * k; img.data[j + c] = srgb(e / (1 + e)); }
      img.data[j + 3] = 255;
    }
  }
  p.ctx.putImageData(img, x0, y0);
}

function repaintAll() {
  for (const p of state.pages) paint(p, [0, 0, p.width, p.height]);
  drawOverlay();
}

function drawOverlay() {
  for (const p of state.pages) {
    const o = p.overlay.getContext("2d");
    o.clearRect(0, 0, p.width, p.height);
  }
  if (!$("showerr").checked) return;
  const max = Math.max(1e-9, ...state.tileErrors.map((t) => t.lux));
  for (const t of state.tileErrors) {
    const p = state.pages[t.page];
    if (!p) continue;
    const o = p.overlay.getContext("2d");
    o.fillStyle = `rgba(255,60,40,${0.15 + 0.5 * (t.lux / max)})`;
    o.fillRect(t.x * state.tileSize, t.y * state.tileSize, state.tileSize, state.tileSize);
  }
}

function autoExposure() {
  const lum = [];
  for (const p of state.pages) {
    for (let i = 0; i < p.lux.length; i += 3 * 7) {
      const l = 0.2126 * p.lux[i] + 0.7152 * p.lux[i + 1] + 0.0722 * p.lux[i + 2];
      if (l > 0) lum.push(l);
    }
  }
  if (!lum.length) return;
  lum.sort((a, b) => a - b);
  const ref = lum[Math.floor(lum.length * 0.9)];
  state.exposure = Math.round(Math.log2(1 / ref) * 4) / 4;
  $("exposure").value = state.exposure;
  $("ev").textContent = `${state.exposure} EV`;
  repaintAll();
}

function showEstimate(m) {
  const e = m.estimate;
  $("seq").textContent = m.seq;
  $("epoch").textContent = m.epoch;
  $("converged").textContent = e.converged ? "yes" : "no";
  $("converged").className = e.converged ? "ok" : "busy";
  $("flux").textContent = `${e.invalid_flux_lm.toPrecision(3)} lm (${(100 * e.relative).toFixed(2)} %)`;
  $("rms").textContent = `${e.rms_lux.toPrecision(3)} lx`;
  $("maxtile").textContent = `${e.max_tile_lux.toPrecision(3)} lx`;
  $("pending").textContent = e.pending_updates;
  $("bytes").textContent = `${state.frames} / ${(state.bytes / 1024).toFixed(0)} KiB`;
  $("gaps").textContent = state.gaps;
  // Whole states (snapshots and deltas) received per second over the last two seconds.
  const now = performance.now() / 1000;
  state.arrivals.push(now);
  while (state.arrivals.length && state.arrivals[0] < now - 2) state.arrivals.shift();
  $("rate").textContent = (state.arrivals.length / 2).toFixed(1);
  $("state").textContent = e.converged ? "converged" : "updating";
  $("state").className = e.converged ? "ok" : "busy";
  state.history.push([performance.now() / 1000, e.rms_lux]);
  if (state.history.length > 600) state.history.shift();
  drawChart();
}

function drawChart() {
  const c = $("chart"), g = c.getContext("2d");
  g.clearRect(0, 0, c.width, c.height);
  const h = state.history;
  if (h.length < 2) return;
  const t0 = h[0][0], t1 = h[h.length - 1][0] || t0 + 1;
  const ys = h.map(([, y]) => Math.log10(Math.max(y, 1e-6)));
  const lo = Math.min(...ys), hi = Math.max(...ys, lo + 1);
  g.strokeStyle = "#f0c060"; g.beginPath();
  h.forEach(([t], i) => {
    const x = ((t - t0) / Math.max(t1 - t0, 1e-3)) * (c.width - 4) + 2;
    const y = c.height - 4 - ((ys[i] - lo) / (hi - lo)) * (c.height - 8);
    i ? g.lineTo(x, y) : g.moveTo(x, y);
  });
  g.stroke();
  g.fillStyle = "#999";
  g.fillText(`${Math.pow(10, hi).toPrecision(2)} lx`, 4, 12);
  g.fillText(`${Math.pow(10, lo).toPrecision(2)} lx`, 4, c.height - 6);
}

// Closes a snapshot or delta: applies it when whole, asks for a snapshot after a gap.
function onState(m) {
  const whole = m.type === "snapshot"
    ? m.frames === state.framesSince
    : state.at !== null && m.base === state.at && m.frames === state.framesSince;
  state.framesSince = 0;
  if (!whole) {
    if (state.at !== null) state.gaps++;
    state.at = null;
    send({ type: "resync", id: "resync" });
    return;
  }
  state.at = m.seq;
  state.tileErrors = m.tile_estimates || [];
  for (const p of state.pages) { for (const r of p.dirty) paint(p, r); p.dirty = []; }
  if (m.type === "snapshot" && !state.autoDone) { state.autoDone = true; autoExposure(); }
  drawOverlay();
  showEstimate(m);
}

function send(m) { if (state.ws && state.ws.readyState === 1) state.ws.send(JSON.stringify(m)); }

// A canvas per page. A `pages` message (the atlas gained pages, or a scene was uploaded)
// keeps the pages of the same size and makes the others anew.
function setPages(pages) {
  const box = $("pages");
  const same = (p, pg) => p && p.width === pg.width && p.height === pg.height;
  if (pages.length < state.pages.length || pages.some((pg, i) => state.pages[i] && !same(state.pages[i], pg))) {
    box.innerHTML = "";
    state.pages = [];
  }
  for (let i = state.pages.length; i < pages.length; i++) state.pages.push(makePage(box, pages[i], i));
}

function makePage(box, pg, i) {
  const div = document.createElement("div");
  div.className = "page";
  div.title = `page ${i}: ${pg.width}×${pg.height}`;
  const canvas = document.createElement("canvas");
  canvas.width = pg.width; canvas.height = pg.height;
  const overlay = document.createElement("canvas");
  overlay.width = pg.width; overlay.height = pg.height; overlay.className = "overlay";
  div.append(canvas, overlay);
  box.append(div);
  const resize = () => { overlay.style.width = canvas.clientWidth + "px"; overlay.style.height = canvas.clientHeight + "px"; };
  requestAnimationFrame(resize);
  return { width: pg.width, height: pg.height, lux: new Float32Array(pg.width * pg.height * 3),
           ctx: canvas.getContext("2d"), overlay, dirty: [] };
}

function onWelcome(m) {
  state.tileSize = m.tile_size;
  state.role = m.role;
  $("pages").innerHTML = "";
  state.pages = [];
  setPages(m.pages);
  send({ type: "subscribe", id: "sub", encoding: "rgbe", tile_estimates: true });
  send({ type: "scene", id: "scene" });
  const editor = m.role === "editor";
  $("move").disabled = !editor; $("dim").disabled = !editor;
}

function connect(token) {
  if (state.ws) { state.ws.onclose = null; state.ws.close(); }
  const ws = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws`);
  ws.binaryType = "arraybuffer";
  state.ws = ws; state.at = null; state.framesSince = 0; state.autoDone = false;
  ws.onopen = () => {
    $("conn").textContent = "open"; $("conn").className = "ok";
    const hello = { type: "hello", id: "hello", protocol: [1], role: token ? "editor" : "viewer", client: "kiln web viewer" };
    if (token) hello.token = token;
    send(hello);
  };
  ws.onclose = () => {
    $("conn").textContent = "closed — retrying"; $("conn").className = "bad";
    setTimeout(() => connect(token), 1000);
  };
  ws.onmessage = (ev) => {
    if (typeof ev.data !== "string") { onFrame(ev.data); return; }
    const m = JSON.parse(ev.data);
    switch (m.type) {
      case "welcome": onWelcome(m); break;
      case "snapshot": case "update": onState(m); break;
      case "pages": setPages(m.pages); break;
      case "scene": state.scene = m; break;
      case "ack": log(`edit ${m.id} accepted: epoch ${m.epoch}`); break;
      case "error":
        log(`error ${m.code}${m.field ? " (" + m.field + ")" : ""}: ${m.message}`);
        if (m.id === "hello") connect(null);
        break;
    }
  };
}

function log(text) {
  const d = document.createElement("div");
  d.textContent = text;
  $("editlog").prepend(d);
}

// The first object that is not a wall-sized quad: the demo's boxes.
function movable() {
  if (!state.scene) return null;
  const objs = state.scene.objects.filter((o) => o.triangles > 2);
  return objs.length ? objs[objs.length - 1] : state.scene.objects[0];
}

$("exposure").oninput = (e) => { state.exposure = +e.target.value; $("ev").textContent = `${state.exposure} EV`; repaintAll(); };
$("auto").onclick = autoExposure;
$("showerr").onchange = drawOverlay;
$("login").onclick = () => connect($("token").value.trim());
$("move").onclick = () => {
  const o = movable();
  if (!o) return;
  const t = o.transform;
  t.translation[0] = t.translation[0] > 0 ? t.translation[0] - 0.3 : t.translation[0] + 0.3;
  send({ type: "edit", id: `move${state.nextId++}`, edit: { edit: "move_object", object: o.id, transform: t } });
  send({ type: "scene", id: "scene" });
};
$("dim").onclick = () => {
  if (!state.scene || !state.scene.lights.length) return;
  const l = state.scene.lights[0];
  let intensity;
  if (state.undim) {
    // Brighten back to what it was before the dim, whatever the scene says now (a refresh
    // after another edit already carries the dimmed value).
    intensity = state.undim;
    state.undim = null;
  } else {
    const [kind, value] = Object.entries(l.light.intensity)[0];
    state.undim = { [kind]: value };
    intensity = { [kind]: value / 4 };
  }
  send({ type: "edit", id: `dim${state.nextId++}`, edit: { edit: "modify_light", light: l.id, change: { intensity } } });
  send({ type: "scene", id: "scene" });
};

const params = new URLSearchParams(location.search);
// Opened with ?token=, the field shows it (and a reconnect from the button keeps it).
$("token").value = params.get("token") || "";
connect(params.get("token"));
