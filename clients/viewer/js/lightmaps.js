// The lightmap pages on the GPU: one RGBE texture per page, updated in place tile by tile
// from the server's frames, and one texel per tile of error estimate. The RGBE bytes go to
// the GPU as they came (the surface shader decodes them and filters after decoding, which
// a filtered RGBE texture would get wrong across exponent steps); the page's bytes stay
// here too, for exposure, the legend's range and the atlas tab.
import * as THREE from "three";

export function decodeRgbe(bytes, i) {
  const e = bytes[i + 3];
  if (e === 0) return [0, 0, 0];
  const f = Math.pow(2, e - 136);
  return [(bytes[i] + 0.5) * f, (bytes[i + 1] + 0.5) * f, (bytes[i + 2] + 0.5) * f];
}

export const luminance = (c) => 0.2126 * c[0] + 0.7152 * c[1] + 0.0722 * c[2];

class Page {
  constructor(info, tileSize) {
    this.width = info.width;
    this.height = info.height;
    this.tilesX = info.tiles_x;
    this.tilesY = info.tiles_y;
    this.tileSize = tileSize;
    this.rgbe = new Uint8Array(this.width * this.height * 4);
    this.texture = new THREE.DataTexture(this.rgbe, this.width, this.height, THREE.RGBAFormat, THREE.UnsignedByteType);
    this.texture.minFilter = this.texture.magFilter = THREE.NearestFilter;
    this.texture.generateMipmaps = false;
    this.texture.colorSpace = THREE.NoColorSpace;
    this.texture.needsUpdate = true;
    // The same bytes as a texture that never reaches the GPU: three.js copies a region of a
    // source it has not uploaded straight from its data (an uploaded one it copies on the
    // GPU, which from the page's own texture would copy the old texels).
    this.source = new THREE.DataTexture(this.rgbe, this.width, this.height, THREE.RGBAFormat, THREE.UnsignedByteType);
    this.errors = new Float32Array(this.tilesX * this.tilesY);
    this.errorTexture = new THREE.DataTexture(this.errors, this.tilesX, this.tilesY, THREE.RedFormat, THREE.FloatType);
    this.errorTexture.minFilter = this.errorTexture.magFilter = THREE.NearestFilter;
    this.errorTexture.generateMipmaps = false;
    this.errorTexture.needsUpdate = true;
    this.uploaded = false; // the texture exists on the GPU (sub-image updates need it)
    this.dirty = []; // rectangles the atlas tab has not painted yet
  }

  same(info) { return info.width === this.width && info.height === this.height; }

  dispose() { this.texture.dispose(); this.errorTexture.dispose(); }
}

export class Lightmaps {
  constructor(renderer) {
    this.renderer = renderer;
    this.pages = [];
    this.tileSize = 64;
    this.maxTileError = 0;
    this.version = 0; // bumps on every applied state
    this.uploadMs = []; // script time per applied state, the last 100
  }

  // A page layout (`welcome` or `pages`): pages of the same size are kept, others made anew.
  setLayout(infos, tileSize) {
    this.tileSize = tileSize || this.tileSize;
    const keep = infos.length >= this.pages.length && this.pages.every((p, i) => p.same(infos[i]));
    if (!keep) { this.pages.forEach((p) => p.dispose()); this.pages = []; }
    for (let i = this.pages.length; i < infos.length; i++) this.pages.push(new Page(infos[i], this.tileSize));
  }

  // Applies one whole state's frames and tile estimates.
  apply(frames, tileEstimates) {
    const t0 = performance.now();
    const byPage = new Map();
    for (const f of frames) {
      const p = this.pages[f.page];
      if (!p || f.x0 + f.width > p.width || f.y0 + f.height > p.height) continue;
      const rowBytes = f.width * 4;
      for (let y = 0; y < f.height; y++) {
        p.rgbe.set(f.texels.subarray(y * rowBytes, (y + 1) * rowBytes), ((f.y0 + y) * p.width + f.x0) * 4);
      }
      if (!byPage.has(f.page)) byPage.set(f.page, []);
      byPage.get(f.page).push(f);
      p.dirty.push([f.x0, f.y0, f.width, f.height]);
    }
    for (const [i, list] of byPage) {
      const p = this.pages[i];
      this.upload(p, list);
      // While the atlas tab is hidden its rectangles pile up: past a page's worth, one.
      if (p.dirty.length > p.tilesX * p.tilesY) p.dirty = [[0, 0, p.width, p.height]];
    }
    if (tileEstimates) {
      for (const p of this.pages) p.errors.fill(0);
      this.maxTileError = 0;
      for (const t of tileEstimates) {
        const p = this.pages[t.page];
        if (!p || t.x >= p.tilesX || t.y >= p.tilesY) continue;
        p.errors[t.y * p.tilesX + t.x] = t.lux;
        this.maxTileError = Math.max(this.maxTileError, t.lux);
      }
      for (const p of this.pages) p.errorTexture.needsUpdate = true;
    }
    this.version++;
    this.uploadMs.push(performance.now() - t0);
    if (this.uploadMs.length > 100) this.uploadMs.shift();
  }

  // Sends a page's changed tiles to its texture: their bounding rectangle in one upload when
  // they fill most of it, else tile by tile; the whole page before its first draw.
  upload(p, frames) {
    if (!p.uploaded) {
      this.renderer.initTexture(p.texture);
      p.uploaded = true;
      return;
    }
    let x0 = Infinity, y0 = Infinity, x1 = 0, y1 = 0, area = 0;
    for (const f of frames) {
      x0 = Math.min(x0, f.x0); y0 = Math.min(y0, f.y0);
      x1 = Math.max(x1, f.x0 + f.width); y1 = Math.max(y1, f.y0 + f.height);
      area += f.width * f.height;
    }
    const rects = (x1 - x0) * (y1 - y0) <= 2 * area
      ? [[x0, y0, x1 - x0, y1 - y0]]
      : frames.map((f) => [f.x0, f.y0, f.width, f.height]);
    const box = new THREE.Box2();
    const at = new THREE.Vector2();
    for (const [x, y, w, h] of rects) {
      box.min.set(x, y); box.max.set(x + w, y + h); at.set(x, y);
      this.renderer.copyTextureToTexture(p.source, p.texture, box, at);
    }
  }

  // The texel's lux (linear RGB), or null outside the pages.
  texel(page, x, y) {
    const p = this.pages[page];
    if (!p || x < 0 || y < 0 || x >= p.width || y >= p.height) return null;
    return decodeRgbe(p.rgbe, (y * p.width + x) * 4);
  }

  // Illuminance (luminance-weighted lux) at the given quantiles over lit texels, sampled.
  quantiles(qs) {
    const lum = [];
    for (const p of this.pages) {
      const n = p.width * p.height;
      const stride = Math.max(1, Math.floor(n / 20000));
      for (let i = 0; i < n; i += stride) {
        const y = luminance(decodeRgbe(p.rgbe, i * 4));
        if (y > 0) lum.push(y);
      }
    }
    if (!lum.length) return null;
    lum.sort((a, b) => a - b);
    return qs.map((q) => lum[Math.min(lum.length - 1, Math.floor(q * lum.length))]);
  }
}
