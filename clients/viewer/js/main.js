// kiln web viewer: wires the stream, the live lightmap pages, the 3D and atlas views, the
// edit controls and the progress display together.
import * as THREE from "three";
import { Stream } from "./stream.js";
import { Lightmaps, luminance } from "./lightmaps.js";
import { View3d } from "./view3d.js";
import { AtlasView } from "./atlas.js";
import { Editor } from "./editing.js";
import { Progress } from "./progress.js";
import { rampColor } from "./surface.js";

const $ = (id) => document.getElementById(id);

// Script errors show in the edit log too: a viewer that silently stops is worse.
window.addEventListener("error", (e) => log(`viewer error: ${e.message}`));
window.addEventListener("unhandledrejection", (e) => log(`viewer error: ${e.reason && e.reason.message}`));

const app = {
  scene: null,        // the last `scene` message
  sceneEpoch: -1,     // its epoch
  sceneRequest: null, // a scene request in flight
  selection: null,    // {kind: "object"|"light", id, node}
  gesture: null,      // {key, label, before} while a gizmo or a control is held
  lastProbe: null,
  probes: 0,          // readings shown
  exposureEv: 6,
  autoDone: false,
  glb: { loads: 0, loading: null, again: false },
  lux: { min: 1, max: 1000 },
};

const view = new View3d($("view3d"), { click: onPick, gizmoDrag: onGizmo });
const lightmaps = new Lightmaps(view.renderer);
const atlas = new AtlasView($("pages"));
const progress = new Progress();
const stream = new Stream({
  welcome: onWelcome,
  pages: (m) => { lightmaps.setLayout(m.pages); reloadGlb(); },
  state: onState,
  scene: onScene,
  closed: () => { $("conn").textContent = "closed — retrying"; $("conn").className = "bad"; },
  log,
});
const editor = new Editor(stream, {
  log,
  history: (canUndo, canRedo) => { $("undo").disabled = !canUndo; $("redo").disabled = !canRedo; },
  restore: restoreLocally,
});
setInterval(() => progress.rates(stream, view), 1000);

function log(text) {
  const d = document.createElement("div");
  d.textContent = text;
  $("editlog").prepend(d);
  while ($("editlog").childNodes.length > 200) $("editlog").lastChild.remove();
}

function isEditor() { return stream.role === "editor"; }

// ---- stream ----

function onWelcome(m) {
  $("conn").textContent = "open"; $("conn").className = "ok";
  $("role").textContent = m.role === "editor" ? "editor" : "viewer (read-only)";
  $("light-pick").disabled = m.role !== "editor";
  lightmaps.setLayout(m.pages, m.tile_size);
  view.uniforms.tileSize.value = m.tile_size;
  app.autoDone = false;
  reloadGlb();
  refreshScene();
}

function onState(m, frames) {
  lightmaps.apply(frames, m.tile_estimates);
  view.uniforms.maxTileError.value = lightmaps.maxTileError;
  if (!app.autoDone && m.type === "snapshot") { app.autoDone = true; autoExposure(); fitLuxRange(); }
  view.requestRender();
  atlas.paint(lightmaps, exposureScale(), $("showerr").checked);
  progress.show(m, stream, view, lightmaps);
  if (m.epoch !== app.sceneEpoch) refreshScene();
}

// Asks for the scene once per epoch change (one request at a time, the latest wins).
function refreshScene() {
  if (app.sceneRequest) { app.sceneAgain = true; return; }
  app.sceneRequest = stream.request({ type: "scene" })
    .catch(() => null)
    .finally(() => {
      app.sceneRequest = null;
      if (app.sceneAgain) { app.sceneAgain = false; refreshScene(); }
    });
}

function onScene(m) {
  app.scene = m;
  app.sceneEpoch = m.epoch;
  view.setLights(m.lights);
  view.setTransforms(m.objects, (id) => editor.busy(`object:${id}`) || (app.gesture && app.gesture.key === `object:${id}`));
  // Objects added or removed since the GLB was read: read it again.
  const ids = new Set(m.objects.map((o) => o.id));
  if (app.glb.loads && !app.glb.loading && (ids.size !== view.nodes.size || [...view.nodes.keys()].some((id) => !ids.has(id)))) reloadGlb();
  const pick = $("light-pick");
  const chosen = pick.value;
  pick.innerHTML = '<option value="">lights…</option>' +
    m.lights.map((l) => `<option value="${l.id}">${escapeHtml(l.light.name)}</option>`).join("");
  pick.value = chosen;
  showSelection();
}

// Loads /scene.glb; a request while one loads runs once it has finished.
function reloadGlb() {
  if (app.glb.loading) { app.glb.again = true; return; }
  app.glb.loading = view.load("scene.glb", lightmaps)
    .then(() => {
      app.glb.loads++;
      // The selected object's node is a new one now (or gone with its object).
      const s = app.selection;
      if (s && s.kind === "object") select(view.nodes.has(s.id) ? { ...s, node: view.nodes.get(s.id) } : null);
      if (app.scene) onScene(app.scene);
    })
    .catch((e) => log(`could not load scene.glb: ${e.message}`))
    .finally(() => {
      app.glb.loading = null;
      if (app.glb.again) { app.glb.again = false; reloadGlb(); }
    });
}

// ---- exposure and false colour ----

function exposureScale() { return 1 / (1.2 * Math.pow(2, app.exposureEv)); }

function setExposure(ev) {
  app.exposureEv = ev;
  view.uniforms.exposure.value = exposureScale();
  $("exposure").value = ev;
  $("ev").textContent = `EV₁₀₀ ${ev}`;
  for (const p of lightmaps.pages) p.dirty = [[0, 0, p.width, p.height]];
  atlas.paint(lightmaps, exposureScale(), $("showerr").checked);
  view.requestRender();
}

// EV₁₀₀ = log2(L · S / K) for the median texel seen on a mid-grey (albedo 0.5) surface.
function autoExposure() {
  const q = lightmaps.quantiles([0.5]);
  if (!q) return;
  const L = 0.5 * q[0] / Math.PI;
  setExposure(Math.round(Math.log2(L * 100 / 12.5) * 4) / 4);
}

// The legend spans the lit texels from the 2nd to the 98th percentile, widened to 1-2-5 steps.
function fitLuxRange() {
  const q = lightmaps.quantiles([0.02, 0.98]);
  if (!q) return;
  setLuxRange(niceBelow(q[0]), niceAbove(q[1]));
}

function niceSteps(lo, hi) {
  const out = [];
  for (let k = Math.floor(Math.log10(lo)) - 1; k <= Math.ceil(Math.log10(hi)) + 1; k++) {
    for (const m of [1, 2, 5]) out.push(m * Math.pow(10, k));
  }
  return out;
}
function niceBelow(x) { return niceSteps(x, x).filter((s) => s <= x).pop() || x; }
function niceAbove(x) { return niceSteps(x, x).find((s) => s >= x) || x; }

function setLuxRange(min, max) {
  if (!(min > 0) || !(max > min)) return;
  app.lux = { min, max };
  view.uniforms.luxLogMin.value = Math.log10(min);
  view.uniforms.luxLogMax.value = Math.log10(max);
  $("lux-min").value = min; $("lux-max").value = max;
  drawLegend();
  view.requestRender();
}

function drawLegend() {
  const c = $("legend-ramp"), g = c.getContext("2d");
  for (let y = 0; y < c.height; y++) {
    const [r, gr, b] = rampColor(1 - y / (c.height - 1)).map((v) => Math.round(255 * v));
    g.fillStyle = `rgb(${r},${gr},${b})`;
    g.fillRect(0, y, c.width, 1);
  }
  const lo = Math.log10(app.lux.min), hi = Math.log10(app.lux.max);
  const ticks = niceSteps(app.lux.min, app.lux.max).filter((s) => s >= app.lux.min * 0.999 && s <= app.lux.max * 1.001);
  const shown = ticks.length > 9 ? ticks.filter((s) => Math.abs(s / Math.pow(10, Math.round(Math.log10(s))) - 1) < 1e-6 || s === ticks[0] || s === ticks[ticks.length - 1]) : ticks;
  $("legend-ticks").innerHTML = shown.map((s) => {
    const top = (1 - (Math.log10(s) - lo) / (hi - lo)) * c.height;
    return `<span style="top:${top.toFixed(1)}px">${formatLux(s)}</span>`;
  }).join("");
}

function formatLux(x) {
  if (x >= 1000) return `${+(x / 1000).toPrecision(3)}k lx`;
  return `${+x.toPrecision(3)} lx`;
}

function setMode(mode) {
  $("mode").value = mode;
  view.uniforms.mode.value = mode === "lux" ? 1 : 0;
  $("legend").hidden = mode !== "lux";
  $("lux-range").hidden = mode !== "lux";
  view.requestRender();
}

// ---- picking, probes and selection ----

function onPick(pick) {
  if (pick.light !== null) { select({ kind: "light", id: pick.light, node: view.lights.get(pick.light) }); return; }
  if (!pick.point) { select(null); view.showMarker(null); $("probe-readout").hidden = true; return; }
  probe(pick.point, pick.normal);
  if (isEditor() && pick.object !== null) select({ kind: "object", id: pick.object, node: pick.node });
}

async function probe(point, normal) {
  view.showMarker(point);
  const readout = $("probe-readout");
  readout.hidden = false;
  readout.textContent = "reading…";
  const position = point.toArray(), n = normal.toArray();
  try {
    const r = await stream.request({ type: "probe", points: [{ position, normal: n }], source: "lights" });
    const lux = r.lux[0];
    if (!lux) {
      readout.textContent = `no reading here: ${(r.reasons && r.reasons[0]) || "unknown"}`;
      app.lastProbe = { position, normal: n, lux: null, reason: r.reasons && r.reasons[0] };
      return;
    }
    const y = luminance(lux);
    readout.innerHTML = `<b>${y.toPrecision(4)} lx</b> <small>RGB ${lux.map((c) => c.toPrecision(3)).join(" / ")} · ` +
      `at ${position.map((c) => c.toFixed(3)).join(", ")} m</small>`;
    app.lastProbe = { position, normal: n, lux, illuminance: y };
    app.probes++;
  } catch (e) {
    readout.textContent = `probe refused: ${e.message}`;
  }
}

function select(sel) {
  app.selection = sel && sel.node ? sel : null;
  // A viewer sees what it picked; only an editor gets the gizmo.
  view.select(app.selection && isEditor() ? app.selection.node : null);
  if (app.selection && app.selection.kind === "light") view.gizmo.setMode(view.gizmo.mode === "scale" ? "translate" : view.gizmo.mode);
  if (app.selection && app.selection.kind === "light") $("light-pick").value = String(app.selection.id);
  showSelection();
}

function showSelection() {
  const s = app.selection;
  $("object-edit").hidden = !(s && s.kind === "object");
  $("light-edit").hidden = !(s && s.kind === "light");
  if (!s) { $("selection").textContent = "Click a surface to read its illuminance; with the editor token, to select its object."; return; }
  if (s.kind === "object") {
    const o = app.scene && app.scene.objects.find((x) => x.id === s.id);
    $("selection").textContent = `object ${s.id}: ${o ? o.name : ""}`;
    ["x", "y", "z"].forEach((k, i) => { if (document.activeElement !== $(`pos-${k}`)) $(`pos-${k}`).value = s.node.position.getComponent(i).toFixed(3); });
  } else {
    const l = app.scene && app.scene.lights.find((x) => x.id === s.id);
    if (!l) return;
    $("selection").textContent = `light ${s.id}: ${l.light.name} (${l.light.aperture.shape})`;
    const [kind, value] = Object.entries(l.light.intensity)[0];
    if (document.activeElement !== $("light-intensity")) $("light-intensity").value = +value.toPrecision(6);
    $("light-unit").textContent = { lumens: "lm", candela: "cd", lux: "lx" }[kind] || kind;
    const c = new THREE.Color().setRGB(...l.light.color, THREE.LinearSRGBColorSpace);
    if (document.activeElement !== $("light-color")) $("light-color").value = `#${c.getHexString()}`;
  }
}

// ---- edits ----

const round = (v) => v.map((x) => +x.toPrecision(7));

function objectEdit(id, node) {
  return { edit: "move_object", object: id,
    transform: { translation: round(node.position.toArray()), rotation: round(node.quaternion.toArray()), scale: round(node.scale.toArray()) } };
}

function lightPlacement(id, node) {
  return { edit: "modify_light", light: id, change: { position: round(node.position.toArray()), rotation: round(node.quaternion.toArray()) } };
}

function sceneLight(id) { return app.scene && app.scene.lights.find((l) => l.id === id); }

function lightSetting(id, field) {
  const l = sceneLight(id);
  return l ? { edit: "modify_light", light: id, change: { [field]: l.light[field] } } : null;
}

function targetOf(node) {
  if (!node) return null;
  if (node.userData.kilnObject !== undefined) return { key: `object:${node.userData.kilnObject}`, edit: () => objectEdit(node.userData.kilnObject, node) };
  if (node.userData.light !== undefined) return { key: `light:${node.userData.light}`, edit: () => lightPlacement(node.userData.light, node) };
  return null;
}

function onGizmo(phase, node) {
  const t = targetOf(node);
  if (!t || !isEditor()) return;
  if (phase === "start") app.gesture = { key: t.key, before: t.edit() };
  else if (phase === "move") editor.live(t.key, t.edit());
  else if (app.gesture) {
    editor.commit(t.key, `${view.gizmo.mode} ${t.key}`, [app.gesture.before], [t.edit()]);
    app.gesture = null;
  }
  showSelection();
}

// After an undo or redo, the page shows the restored values before the server confirms.
function restoreLocally(edits) {
  for (const e of edits) {
    if (e.edit === "move_object") {
      const node = view.nodes.get(e.object);
      if (!node) continue;
      node.position.fromArray(e.transform.translation);
      node.quaternion.fromArray(e.transform.rotation);
      node.scale.fromArray(e.transform.scale);
    } else if (e.edit === "modify_light") {
      const l = sceneLight(e.light);
      if (l) Object.assign(l.light, Object.fromEntries(Object.entries(e.change).filter(([, v]) => v !== null)));
      // The emitter under the gizmo is not moved by setLights: put it back here.
      const mesh = view.lights.get(e.light);
      if (mesh && e.change.position) mesh.position.fromArray(e.change.position);
      if (mesh && e.change.rotation) mesh.quaternion.fromArray(e.change.rotation);
    }
  }
  if (app.scene) view.setLights(app.scene.lights);
  view.requestRender();
  showSelection();
}

function moveFromFields() {
  const s = app.selection;
  if (!s || s.kind !== "object") return;
  const before = objectEdit(s.id, s.node);
  const p = ["x", "y", "z"].map((k) => parseFloat($(`pos-${k}`).value));
  if (p.some((v) => !Number.isFinite(v))) { showSelection(); return; }
  s.node.position.fromArray(p);
  editor.commit(`object:${s.id}`, `move object ${s.id}`, [before], [objectEdit(s.id, s.node)]);
  view.requestRender();
}

// Light intensity and colour: live while the control moves, one history entry per change.
function lightControl(field, read) {
  return {
    input() {
      const s = app.selection;
      if (!s || s.kind !== "light" || !isEditor()) return;
      const value = read();
      if (value === null) return;
      const key = `light:${s.id}:${field}`;
      if (!app.gesture || app.gesture.key !== key) app.gesture = { key, before: lightSetting(s.id, field) };
      sceneLight(s.id).light[field] = value;
      editor.live(key, { edit: "modify_light", light: s.id, change: { [field]: value } });
    },
    change() {
      const s = app.selection;
      if (!s || s.kind !== "light" || !app.gesture || !app.gesture.key.endsWith(`:${field}`)) return;
      editor.commit(app.gesture.key, `${field} of light ${s.id}`, [app.gesture.before], [lightSetting(s.id, field)]);
      app.gesture = null;
      view.setLights(app.scene.lights);
    },
  };
}

const intensity = lightControl("intensity", () => {
  const v = parseFloat($("light-intensity").value);
  const l = sceneLight(app.selection.id);
  if (!(v >= 0) || !Number.isFinite(v) || !l) return null;
  return { [Object.keys(l.light.intensity)[0]]: v };
});
const colour = lightControl("color", () => {
  const c = new THREE.Color($("light-color").value);
  return round(c.toArray());
});

// ---- controls ----

$("mode").onchange = (e) => setMode(e.target.value);
$("exposure").oninput = (e) => setExposure(+e.target.value);
$("auto").onclick = autoExposure;
$("lux-auto").onclick = fitLuxRange;
$("lux-min").onchange = () => setLuxRange(+$("lux-min").value, app.lux.max);
$("lux-max").onchange = () => setLuxRange(app.lux.min, +$("lux-max").value);
$("showerr").onchange = (e) => {
  view.uniforms.showErrors.value = e.target.checked;
  view.requestRender();
  atlas.paint(lightmaps, exposureScale(), e.target.checked);
};
$("login").onclick = () => stream.connect($("token").value.trim());
$("undo").onclick = () => editor.undo();
$("redo").onclick = () => editor.redo();
for (const k of ["x", "y", "z"]) $(`pos-${k}`).onchange = moveFromFields;
for (const m of ["translate", "rotate", "scale"]) $(`gizmo-${m}`).onclick = () => gizmoMode(m);
$("light-intensity").oninput = intensity.input;
$("light-intensity").onchange = intensity.change;
$("light-color").oninput = colour.input;
$("light-color").onchange = colour.change;
$("light-pick").onchange = (e) => {
  const id = e.target.value === "" ? null : +e.target.value;
  select(id === null ? null : { kind: "light", id, node: view.lights.get(id) });
};
for (const [tab, show] of [["tab-3d", "view3d"], ["tab-atlas", "atlas"]]) {
  $(tab).onclick = () => {
    $("view3d").hidden = show !== "view3d";
    $("atlas").hidden = show !== "atlas";
    $("tab-3d").classList.toggle("active", show === "view3d");
    $("tab-atlas").classList.toggle("active", show === "atlas");
    atlas.visible = show === "atlas";
    if (atlas.visible) atlas.paint(lightmaps, exposureScale(), $("showerr").checked);
    else view.resize();
  };
}

function gizmoMode(m) {
  if (m === "scale" && app.selection && app.selection.kind === "light") return;
  view.gizmo.setMode(m);
  for (const x of ["translate", "rotate", "scale"]) $(`gizmo-${x}`).classList.toggle("active", x === m);
}

window.addEventListener("keydown", (e) => {
  if (e.target instanceof HTMLInputElement) return;
  if ((e.ctrlKey || e.metaKey) && e.key.toLowerCase() === "z") { e.preventDefault(); if (e.shiftKey) editor.redo(); else editor.undo(); return; }
  const modes = { w: "translate", e: "rotate", r: "scale" };
  if (modes[e.key]) gizmoMode(modes[e.key]);
  if (e.key === "Escape") select(null);
});

function escapeHtml(s) {
  return s.replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" })[c]);
}

// What tests driving the page read: its state, and where world points and gizmo handles
// are on screen (so a test can click and drag with real input events).
window.kiln = {
  status: () => JSON.stringify({
    role: stream.role, converged: $("converged").textContent, epoch: app.scene ? app.scene.epoch : null,
    seq: stream.at, glbLoads: app.glb.loads, surfaces: view.surfaces.length, lights: view.lights.size,
    states: stream.stats.states, resyncs: stream.stats.resyncs, skipped: stream.stats.skipped,
    uploadMs: lightmaps.uploadMs, scriptMs: stream.stats.scriptMs, renderMs: view.renderMs, selection: app.selection ? { kind: app.selection.kind, id: app.selection.id } : null,
    probe: app.lastProbe, probes: app.probes, readout: $("probe-readout").hidden ? null : $("probe-readout").textContent,
    legend: !$("legend").hidden, legendTicks: [...$("legend-ticks").children].map((s) => s.textContent),
    undo: !$("undo").disabled, editsInFlight: editor.inFlight + editor.coalescing.size, log: $("editlog").textContent, rate: $("rate").textContent,
    pageVersion: lightmaps.version,
  }),
  project: (p) => view.project(p),
  gizmoHandle: (axis) => {
    // TransformControls keeps its handles private; their picking meshes are where a press
    // grabs the axis.
    const picker = view.gizmo._gizmo.picker[view.gizmo.mode];
    const handle = picker.children.find((c) => c.name === axis);
    if (!handle || !view.gizmo.object) return null;
    view.gizmo.getHelper().updateMatrixWorld(true);
    return view.project(new THREE.Box3().setFromObject(handle).getCenter(new THREE.Vector3()).toArray());
  },
  texel: (page, x, y) => lightmaps.texel(page, x, y),
};

const params = new URLSearchParams(location.search);
const vector = (name) => {
  const v = (params.get(name) || "").split(",").map(Number);
  return v.length === 3 && v.every(Number.isFinite) ? v : null;
};
if (vector("camera") && vector("target")) view.start = { position: vector("camera"), target: vector("target") };
// Opened with ?token=, the field shows it (and a reconnect from the button keeps it).
$("token").value = params.get("token") || "";
setMode("lux" === params.get("mode") ? "lux" : "lit");
drawLegend();
stream.connect(params.get("token"));
