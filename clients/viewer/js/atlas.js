// The atlas tab: every lightmap page flat, exposed and tone-mapped like the 3D view's
// illuminance (E, not the lit colour: the atlas has no albedo), with the tile error overlay.
// It paints only while shown; pages changed meanwhile are painted when it is shown again.
import { decodeRgbe } from "./lightmaps.js";

const srgb = (x) => {
  x = Math.min(Math.max(x, 0), 1);
  return 255 * (x <= 0.0031308 ? 12.92 * x : 1.055 * Math.pow(x, 1 / 2.4) - 0.055);
};

export class AtlasView {
  constructor(box) {
    this.box = box;
    this.canvases = [];
    this.visible = false;
  }

  // Matches the canvases to the pages (after a layout change, anew).
  layout(pages) {
    const same = this.canvases.length === pages.length &&
      this.canvases.every((c, i) => c.canvas.width === pages[i].width && c.canvas.height === pages[i].height);
    if (same) return;
    this.box.innerHTML = "";
    this.canvases = pages.map((p, i) => {
      const div = document.createElement("div");
      div.className = "page";
      div.title = `page ${i}: ${p.width}×${p.height}`;
      const canvas = document.createElement("canvas");
      canvas.width = p.width; canvas.height = p.height;
      const overlay = document.createElement("canvas");
      overlay.width = p.width; overlay.height = p.height; overlay.className = "overlay";
      div.append(canvas, overlay);
      this.box.append(div);
      return { canvas, overlay, ctx: canvas.getContext("2d") };
    });
    for (const p of pages) p.dirty = [[0, 0, p.width, p.height]];
  }

  // Paints what changed. `exposure` scales lux before tone mapping (E / π × exposure, as a
  // white surface would show).
  paint(lightmaps, exposure, showErrors) {
    if (!this.visible) return;
    this.layout(lightmaps.pages);
    lightmaps.pages.forEach((p, i) => {
      const c = this.canvases[i];
      for (const [x0, y0, w, h] of p.dirty) {
        const img = c.ctx.createImageData(w, h);
        for (let y = 0; y < h; y++) {
          for (let x = 0; x < w; x++) {
            const rgb = decodeRgbe(p.rgbe, ((y0 + y) * p.width + x0 + x) * 4), j = (y * w + x) * 4;
            for (let k = 0; k < 3; k++) { const e = rgb[k] / Math.PI * exposure; img.data[j + k] = srgb(e / (1 + e)); }
            img.data[j + 3] = 255;
          }
        }
        c.ctx.putImageData(img, x0, y0);
      }
      p.dirty = [];
      const o = c.overlay.getContext("2d");
      o.clearRect(0, 0, p.width, p.height);
      c.overlay.style.width = `${c.canvas.clientWidth}px`;
      c.overlay.style.height = `${c.canvas.clientHeight}px`;
      if (!showErrors || lightmaps.maxTileError <= 0) return;
      for (let ty = 0; ty < p.tilesY; ty++) {
        for (let tx = 0; tx < p.tilesX; tx++) {
          const e = p.errors[ty * p.tilesX + tx];
          if (e <= 0) continue;
          o.fillStyle = `rgba(255,60,40,${0.15 + 0.5 * (e / lightmaps.maxTileError)})`;
          o.fillRect(tx * p.tileSize, ty * p.tileSize, p.tileSize, p.tileSize);
        }
      }
    });
  }
}
