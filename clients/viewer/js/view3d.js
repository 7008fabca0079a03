// The 3D view: the server's lit GLB (`/scene.glb`) drawn with the live lightmap pages,
// orbit / pan / zoom, the scene's lights as emitters, picking, and a gizmo on the selection.
import * as THREE from "three";
import { GLTFLoader } from "three/addons/loaders/GLTFLoader.js";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";
import { TransformControls } from "three/addons/controls/TransformControls.js";
import { sharedUniforms, surfaceMaterial } from "./surface.js";

const CLICK_PIXELS = 5; // a press that moves less than this is a click, not an orbit

export class View3d {
  // `on`: click({object, light, point, normal}) for a pick (nothing hit: all null),
  // gizmoDrag(start|move|end, target).
  constructor(container, on) {
    this.container = container;
    this.on = on;
    this.renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(window.devicePixelRatio);
    this.renderer.outputColorSpace = THREE.SRGBColorSpace;
    container.append(this.renderer.domElement);
    this.scene = new THREE.Scene();
    this.scene.background = new THREE.Color(0x08090b);
    this.camera = new THREE.PerspectiveCamera(40, 1, 0.01, 1000);
    this.orbit = new OrbitControls(this.camera, this.renderer.domElement);
    this.orbit.addEventListener("change", () => this.requestRender());
    this.gizmo = new TransformControls(this.camera, this.renderer.domElement);
    this.gizmo.addEventListener("change", () => this.requestRender());
    this.gizmo.addEventListener("dragging-changed", (e) => {
      this.orbit.enabled = !e.value;
      this.on.gizmoDrag(e.value ? "start" : "end", this.gizmo.object);
    });
    this.gizmo.addEventListener("objectChange", () => this.on.gizmoDrag("move", this.gizmo.object));
    this.scene.add(this.gizmo.getHelper());
    this.uniforms = sharedUniforms();
    this.model = null; // the loaded glTF scene
    this.nodes = new Map(); // object id -> its node
    this.surfaces = []; // meshes that can be picked
    this.lights = new Map(); // light id -> its emitter mesh
    this.lightGroup = new THREE.Group();
    this.scene.add(this.lightGroup);
    this.marker = new THREE.Mesh(new THREE.SphereGeometry(1, 12, 8), new THREE.MeshBasicMaterial({ color: 0x40c0ff }));
    this.marker.visible = false;
    this.scene.add(this.marker);
    this.framed = false;
    this.renders = [];
    this.renderMs = []; // script time per frame drawn, the last 100
    this.pending = false;
    this.watchPointer();
    new ResizeObserver(() => this.resize()).observe(container);
    this.resize();
  }

  resize() {
    const w = this.container.clientWidth, h = this.container.clientHeight;
    if (!w || !h) return;
    this.renderer.setSize(w, h, false);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
    this.requestRender();
  }

  requestRender() {
    if (this.pending) return;
    this.pending = true;
    requestAnimationFrame(() => {
      this.pending = false;
      const t0 = performance.now();
      this.renderer.render(this.scene, this.camera);
      this.renderMs.push(performance.now() - t0);
      if (this.renderMs.length > 100) this.renderMs.shift();
      const now = performance.now() / 1000;
      this.renders.push(now);
      while (this.renders.length && this.renders[0] < now - 2) this.renders.shift();
    });
  }

  // Frames drawn a second, over the last two seconds.
  fps() {
    const now = performance.now() / 1000;
    return this.renders.filter((t) => t >= now - 2).length / 2;
  }

  // Loads the lit GLB and puts the live pages on its surfaces (kiln's extras name each
  // node's object and each material's lightmap page).
  async load(url, lightmaps) {
    const buf = await (await fetch(url, { cache: "no-store" })).arrayBuffer();
    const gltf = await new GLTFLoader().parseAsync(buf, "");
    // The old model's nodes go; the page selects the new node of its object again.
    if (this.gizmo.object && this.gizmo.object.userData.kilnObject !== undefined) this.gizmo.detach();
    if (this.model) this.scene.remove(this.model);
    this.model = gltf.scene;
    this.nodes.clear();
    this.surfaces = [];
    this.model.traverse((o) => {
      const id = o.userData.kiln && o.userData.kiln.object;
      if (id !== undefined) { this.nodes.set(id, o); o.userData.kilnObject = id; }
      if (!o.isMesh) return;
      const m = o.material;
      const pageIndex = m.userData.kiln ? m.userData.kiln.lightmap_page : undefined;
      const emission = m.emissive.clone().multiplyScalar(m.emissiveIntensity);
      o.material = surfaceMaterial(this.uniforms, {
        albedo: m.color, emission, map: m.map,
        page: pageIndex !== undefined ? lightmaps.pages[pageIndex] : null,
        doubleSided: m.side === THREE.DoubleSide,
      });
      m.dispose();
      this.surfaces.push(o);
    });
    this.scene.add(this.model);
    if (!this.framed) { this.frame(); this.framed = true; }
    this.requestRender();
  }

  // Looks at the whole scene from its +Z side (glTF's front), or from `this.start`
  // ({position, target}: the page's ?camera=x,y,z&target=x,y,z) where given.
  frame() {
    const box = new THREE.Box3().setFromObject(this.model);
    if (box.isEmpty()) return;
    let centre = box.getCenter(new THREE.Vector3());
    const radius = box.getSize(new THREE.Vector3()).length() / 2;
    let distance = radius / Math.sin(THREE.MathUtils.degToRad(this.camera.fov / 2)) * 0.85;
    this.camera.position.copy(centre).add(new THREE.Vector3(0, 0, distance));
    if (this.start) {
      this.camera.position.fromArray(this.start.position);
      centre = new THREE.Vector3().fromArray(this.start.target);
      distance = Math.max(this.camera.position.distanceTo(centre), radius);
    }
    this.camera.near = distance / 200;
    this.camera.far = distance * 20;
    this.camera.updateProjectionMatrix();
    this.orbit.target.copy(centre);
    this.orbit.update();
    this.markerScale = radius / 150;
  }

  // The scene's lights as emitters of their aperture's shape and colour (their light is in
  // the lightmap; these show where they are and let them be picked).
  setLights(lights) {
    const keep = new Set(lights.map((l) => l.id));
    for (const [id, mesh] of this.lights) {
      if (!keep.has(id)) { this.lightGroup.remove(mesh); this.lights.delete(id); }
    }
    for (const { id, light } of lights) {
      let mesh = this.lights.get(id);
      const shape = JSON.stringify(light.aperture);
      if (!mesh || mesh.userData.shape !== shape) {
        if (mesh) this.lightGroup.remove(mesh);
        mesh = new THREE.Mesh(apertureGeometry(light.aperture, this.markerScale || 0.01),
          new THREE.MeshBasicMaterial({ side: THREE.DoubleSide }));
        mesh.userData = { light: id, shape };
        this.lightGroup.add(mesh);
        this.lights.set(id, mesh);
      }
      if (this.gizmo.object !== mesh) {
        mesh.position.fromArray(light.position);
        mesh.quaternion.fromArray(light.rotation);
      }
      const c = light.color, peak = Math.max(c[0], c[1], c[2], 1e-6);
      mesh.material.color.setRGB(c[0] / peak, c[1] / peak, c[2] / peak, THREE.LinearSRGBColorSpace);
    }
    this.requestRender();
  }

  // Object transforms as the server holds them; the node under the gizmo keeps its own.
  setTransforms(objects, except) {
    for (const o of objects) {
      const node = this.nodes.get(o.id);
      if (!node || node === this.gizmo.object || except(o.id)) continue;
      const t = o.transform;
      node.position.fromArray(t.translation);
      if (t.rotation) node.quaternion.fromArray(t.rotation);
      if (t.scale) node.scale.fromArray(t.scale);
    }
    this.requestRender();
  }

  select(target) {
    if (target) this.gizmo.attach(target); else this.gizmo.detach();
    this.requestRender();
  }

  showMarker(point) {
    this.marker.visible = !!point;
    if (point) { this.marker.position.copy(point); this.marker.scale.setScalar(this.markerScale || 0.01); }
    this.requestRender();
  }

  watchPointer() {
    const el = this.renderer.domElement;
    let down = null;
    el.addEventListener("pointerdown", (e) => {
      // The gizmo's own listener ran first: a press on one of its handles is a drag.
      down = { x: e.clientX, y: e.clientY, gizmo: this.gizmo.dragging };
    });
    el.addEventListener("pointerup", (e) => {
      if (!down || down.gizmo) { down = null; return; }
      const moved = Math.hypot(e.clientX - down.x, e.clientY - down.y);
      down = null;
      if (moved < CLICK_PIXELS) this.on.click(this.pick(e.clientX, e.clientY));
    });
  }

  // What is under a point of the page (client pixels): the nearest surface or light.
  pick(clientX, clientY) {
    const r = this.renderer.domElement.getBoundingClientRect();
    const ndc = new THREE.Vector2(((clientX - r.left) / r.width) * 2 - 1, -((clientY - r.top) / r.height) * 2 + 1);
    const ray = new THREE.Raycaster();
    ray.setFromCamera(ndc, this.camera);
    const hit = ray.intersectObjects([...this.surfaces, ...this.lightGroup.children], false)[0];
    if (!hit) return { object: null, light: null, point: null, normal: null };
    if (hit.object.userData.light !== undefined) {
      return { object: null, light: hit.object.userData.light, point: hit.point, normal: null };
    }
    let node = hit.object;
    while (node && node.userData.kilnObject === undefined) node = node.parent;
    const normal = hit.face.normal.clone().transformDirection(hit.object.matrixWorld);
    // The side the camera sees: that is the surface the reading is for.
    if (normal.dot(ray.ray.direction) > 0) normal.negate();
    return { object: node ? node.userData.kilnObject : null, node, light: null, point: hit.point, normal };
  }

  // A world point in client pixels (for tests driving the page with real input events).
  project(p) {
    const v = new THREE.Vector3(...p).project(this.camera);
    const r = this.renderer.domElement.getBoundingClientRect();
    return [r.left + (v.x + 1) / 2 * r.width, r.top + (1 - v.y) / 2 * r.height];
  }
}

function apertureGeometry(a, small) {
  switch (a.shape) {
    case "rectangle": return new THREE.PlaneGeometry(Math.max(a.width, small), Math.max(a.height, small));
    case "disk": return new THREE.CircleGeometry(Math.max(a.radius, small), 32);
    case "sphere": return new THREE.SphereGeometry(Math.max(a.radius, small), 24, 12);
    default: return new THREE.SphereGeometry(small * 3, 16, 8);
  }
}
