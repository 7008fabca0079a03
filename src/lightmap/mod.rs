//! The lightmap: exact fixed-point accumulators per texel, their float view, tiles with
//! versions and dirty tracking, and exports (invariants 1 and 5, docs/invariants.md).
//!
//! Each texel holds, per RGB channel, a 64-bit two's-complement integer: the sum of every
//! baked virtual light's quantized contribution. Adding and subtracting the same
//! contribution returns the same bits, in any order; on the device the same integer is a
//! (lo, hi) pair of u32 with carry, so backends without 64-bit integers work too.
//!
//! Fixed-point range: one unit is 2^-k lux with k chosen per scene by [`scale_for_flux`] so
//! that the whole emitted flux falling on 1 cm² (Φ/10⁻⁴ lx, far above any real texel) is
//! 2^56 units. With 10⁴ lm that is a resolution of 1.4·10⁻⁹ lx and headroom to 1.3·10¹⁰ lx
//! before the 63-bit limit; a single contribution beyond ±2^62 units is clamped there (quantization is the kernel's,
//! [`crate::accumulate::kernel`]).

pub mod export;
pub mod glb;
pub mod rgbe;
pub mod transition;

use crate::atlas::Atlas;
use glam::{Vec2, Vec3};
use std::collections::BTreeSet;

/// Texels per tile side.
pub const TILE_SIZE: u32 = 64;

/// The fixed-point scale (units per lux, a power of two) for a scene emitting `flux` lm.
pub fn scale_for_flux(flux: f64) -> f32 {
    let reference = (flux.max(1e-6)) / 1e-4;
    let k = (56.0 - reference.log2().ceil()).clamp(-100.0, 100.0) as i32;
    2f32.powi(k)
}

/// Identifies a tile.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct TileRef {
    pub page: u32,
    pub x: u32,
    pub y: u32,
}

/// The accumulators of one atlas page.
#[derive(Clone, Debug)]
pub struct PageAccumulator {
    pub width: u32,
    pub height: u32,
    /// Per texel, per channel, the fixed-point sum.
    pub sums: Vec<[i64; 3]>,
    /// Version of each tile (row-major over tiles), bumped when it changes.
    pub tile_versions: Vec<u64>,
}

impl PageAccumulator {
    /// Zeroed accumulators shaped like an atlas page.
    fn zeroed(p: &crate::atlas::AtlasPage) -> PageAccumulator {
        let tiles = (p.width.div_ceil(TILE_SIZE) * p.height.div_ceil(TILE_SIZE)) as usize;
        PageAccumulator {
            width: p.width,
            height: p.height,
            sums: vec![[0; 3]; (p.width * p.height) as usize],
            tile_versions: vec![0; tiles],
        }
    }

    pub fn tiles_x(&self) -> u32 {
        self.width.div_ceil(TILE_SIZE)
    }

    pub fn tiles_y(&self) -> u32 {
        self.height.div_ceil(TILE_SIZE)
    }
}

/// All accumulators of a lightmap, with the fixed-point scale.
#[derive(Clone, Debug)]
pub struct Lightmap {
    pub scale: f32,
    pub pages: Vec<PageAccumulator>,
    dirty: BTreeSet<TileRef>,
    version: u64,
}

/// The fixed-point sums of every page (a snapshot to compare later states with).
pub type Sums = Vec<Vec<[i64; 3]>>;

/// RMS over the atlas's lightmapped (valid) texels of the luminance difference between two
/// snapshots of one lightmap's sums (lx): the measured error of a state against another.
pub fn rms_luminance_difference(atlas: &Atlas, scale: f32, a: &Sums, b: &Sums) -> f64 {
    let scale = scale as f64;
    let (mut sq, mut n) = (0.0f64, 0usize);
    for ((pa, pb), page) in a.iter().zip(b).zip(&atlas.pages) {
        for ((x, y), t) in pa.iter().zip(pb).zip(&page.texels) {
            if t.as_ref().is_none_or(|t| t.invalid) {
                continue;
            }
            let d = |c: usize| (x[c].wrapping_sub(y[c]) as f64 / scale) as f32;
            let l = crate::paths::emitter::luminance(glam::Vec3::new(d(0), d(1), d(2))) as f64;
            sq += l * l;
            n += 1;
        }
    }
    (sq / n.max(1) as f64).sqrt()
}

impl Lightmap {
    /// A snapshot of every page's sums.
    pub fn sums(&self) -> Sums {
        self.pages.iter().map(|p| p.sums.clone()).collect()
    }

    /// Zeroed accumulators shaped like the atlas pages.
    pub fn new(atlas: &Atlas, scale: f32) -> Lightmap {
        let pages = atlas.pages.iter().map(PageAccumulator::zeroed).collect();
        Lightmap {
            scale,
            pages,
            dirty: BTreeSet::new(),
            version: 0,
        }
    }

    /// Follows an atlas change ([`crate::atlas::dynamic`]): zeroed accumulators for the pages
    /// it added, and every tile of the pages whose texels it changed marked, so a publication
    /// takes their new layout (a chart's texels, the dilation around them) at once.
    pub fn follow_atlas(&mut self, atlas: &Atlas, pages: &[u32]) {
        let known = self.pages.len();
        self.pages
            .extend(atlas.pages[known..].iter().map(PageAccumulator::zeroed));
        self.version += 1;
        for &page in pages {
            let p = &mut self.pages[page as usize];
            p.tile_versions.iter_mut().for_each(|v| *v = self.version);
            for y in 0..p.tiles_y() {
                for x in 0..p.tiles_x() {
                    self.dirty.insert(TileRef { page, x, y });
                }
            }
        }
    }

    /// Sets texels of a page to zero (a freed chart's, whose light no record or update
    /// refers to any more) and marks their tiles.
    pub fn zero_texels(&mut self, page: u32, texels: &[u32]) {
        self.version += 1;
        let p = &mut self.pages[page as usize];
        let tiles_x = p.tiles_x();
        for &i in texels {
            p.sums[i as usize] = [0; 3];
            let t = TileRef {
                page,
                x: i % p.width / TILE_SIZE,
                y: i / p.width / TILE_SIZE,
            };
            p.tile_versions[(t.y * tiles_x + t.x) as usize] = self.version;
            self.dirty.insert(t);
        }
    }

    /// Adds per-texel fixed-point deltas to a page (wrapping two's complement: the order of
    /// additions and subtractions never matters) and marks the tiles they touch.
    pub fn add_page_delta(&mut self, page: usize, delta: &[[i64; 3]]) {
        self.version += 1;
        let version = self.version;
        let p = &mut self.pages[page];
        let tiles_x = p.tiles_x();
        for (i, d) in delta.iter().enumerate() {
            if *d == [0; 3] {
                continue;
            }
            let s = &mut p.sums[i];
            for c in 0..3 {
                s[c] = s[c].wrapping_add(d[c]);
            }
            let (x, y) = (i as u32 % p.width, i as u32 / p.width);
            let t = TileRef {
                page: page as u32,
                x: x / TILE_SIZE,
                y: y / TILE_SIZE,
            };
            p.tile_versions[(t.y * tiles_x + t.x) as usize] = version;
            self.dirty.insert(t);
        }
    }

    /// Adds (`sign` 1) or subtracts (-1) sparse per-texel fixed-point changes and marks the
    /// tiles they touch.
    pub fn add_texel_changes(
        &mut self,
        changes: &[crate::accumulate::moved::TexelChange],
        sign: i64,
    ) {
        if changes.is_empty() {
            return;
        }
        self.version += 1;
        let version = self.version;
        for c in changes {
            let p = &mut self.pages[c.page as usize];
            let s = &mut p.sums[c.texel as usize];
            for (s, d) in s.iter_mut().zip(c.delta) {
                *s = s.wrapping_add(d.wrapping_mul(sign));
            }
            let (x, y) = (c.texel % p.width, c.texel / p.width);
            let t = TileRef {
                page: c.page,
                x: x / TILE_SIZE,
                y: y / TILE_SIZE,
            };
            let tiles_x = p.tiles_x();
            p.tile_versions[(t.y * tiles_x + t.x) as usize] = version;
            self.dirty.insert(t);
        }
    }

    /// Sets one tile's accumulators to `sums` (row-major over its texels, as
    /// [`crate::sharding::bus::TileSums`] carries them) and marks it; false, changing
    /// nothing, where the page has no such tile of that size.
    pub fn set_tile(&mut self, t: TileRef, width: u32, height: u32, sums: &[[i64; 3]]) -> bool {
        let Some(p) = self.pages.get_mut(t.page as usize) else {
            return false;
        };
        let (x0, y0) = (t.x * TILE_SIZE, t.y * TILE_SIZE);
        if x0 >= p.width
            || y0 >= p.height
            || width != TILE_SIZE.min(p.width - x0)
            || height != TILE_SIZE.min(p.height - y0)
            || sums.len() != (width * height) as usize
        {
            return false;
        }
        for y in 0..height {
            let row = ((y0 + y) * p.width + x0) as usize;
            p.sums[row..row + width as usize]
                .copy_from_slice(&sums[(y * width) as usize..((y + 1) * width) as usize]);
        }
        self.version += 1;
        let tiles_x = p.tiles_x();
        p.tile_versions[(t.y * tiles_x + t.x) as usize] = self.version;
        self.dirty.insert(t);
        true
    }

    /// Tiles changed since the last call, and clears the set.
    pub fn take_dirty(&mut self) -> Vec<TileRef> {
        std::mem::take(&mut self.dirty).into_iter().collect()
    }

    /// Tiles whose version is above `since`.
    pub fn tiles_since(&self, since: u64) -> Vec<(TileRef, u64)> {
        let mut out = Vec::new();
        for (pi, p) in self.pages.iter().enumerate() {
            for ty in 0..p.tiles_y() {
                for tx in 0..p.tiles_x() {
                    let v = p.tile_versions[(ty * p.tiles_x() + tx) as usize];
                    if v > since {
                        out.push((
                            TileRef {
                                page: pi as u32,
                                x: tx,
                                y: ty,
                            },
                            v,
                        ));
                    }
                }
            }
        }
        out
    }

    /// The latest version of any tile.
    pub fn version(&self) -> u64 {
        self.version
    }

    /// Illuminance (lx) of one texel.
    pub fn texel(&self, page: usize, index: usize) -> [f32; 3] {
        self.pages[page].sums[index].map(|s| (s as f64 / self.scale as f64) as f32)
    }

    /// The float view of a page (lx per channel, row-major), without dilation.
    pub fn page_values(&self, page: usize) -> Vec<[f32; 3]> {
        self.pages[page]
            .sums
            .iter()
            .map(|s| s.map(|v| (v as f64 / self.scale as f64) as f32))
            .collect()
    }

    /// Whether every accumulator is zero.
    pub fn is_zero(&self) -> bool {
        self.pages
            .iter()
            .all(|p| p.sums.iter().all(|s| *s == [0; 3]))
    }
}

/// The view handed out: float values with empty and invalid texels filled from their valid
/// neighbours (`passes` rings), so bilinear filtering at chart edges does not pull in black.
/// Accumulators are never touched.
pub fn dilated(
    values: &[[f32; 3]],
    valid: &[bool],
    width: u32,
    height: u32,
    passes: u32,
) -> Vec<[f32; 3]> {
    let mut out = values.to_vec();
    let mut filled = valid.to_vec();
    for _ in 0..passes {
        let mut next = out.clone();
        let mut next_filled = filled.clone();
        for y in 0..height as i64 {
            for x in 0..width as i64 {
                let i = (y * width as i64 + x) as usize;
                if filled[i] {
                    continue;
                }
                let mut sum = [0.0f32; 3];
                let mut n = 0;
                for (dx, dy) in [
                    (-1, 0),
                    (1, 0),
                    (0, -1),
                    (0, 1),
                    (-1, -1),
                    (1, 1),
                    (-1, 1),
                    (1, -1),
                ] {
                    let (nx, ny) = (x + dx, y + dy);
                    if nx < 0 || ny < 0 || nx >= width as i64 || ny >= height as i64 {
                        continue;
                    }
                    let j = (ny * width as i64 + nx) as usize;
                    if filled[j] {
                        for c in 0..3 {
                            sum[c] += out[j][c];
                        }
                        n += 1;
                    }
                }
                if n > 0 {
                    next[i] = sum.map(|s| s / n as f32);
                    next_filled[i] = true;
                }
            }
        }
        out = next;
        filled = next_filled;
    }
    out
}

/// Bilinear sample of a page view at texel-space `uv` (texel centres at +0.5).
pub fn sample_bilinear(view: &[[f32; 3]], w: u32, h: u32, uv: Vec2) -> Vec3 {
    let x = (uv.x - 0.5).clamp(0.0, w as f32 - 1.0);
    let y = (uv.y - 0.5).clamp(0.0, h as f32 - 1.0);
    let (x0, y0) = (x.floor() as u32, y.floor() as u32);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (fx, fy) = (x - x0 as f32, y - y0 as f32);
    let at = |x: u32, y: u32| Vec3::from_array(view[(y * w + x) as usize]);
    at(x0, y0) * (1.0 - fx) * (1.0 - fy)
        + at(x1, y0) * fx * (1.0 - fy)
        + at(x0, y1) * (1.0 - fx) * fy
        + at(x1, y1) * fx * fy
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scale_resolves_nanolux_for_ten_thousand_lumens() {
        let k = scale_for_flux(1e4);
        assert!((1.0 / k as f64) < 2e-9 && (1.0 / k as f64) > 5e-10);
        assert_eq!(k, 2f32.powi(29));
    }
}
