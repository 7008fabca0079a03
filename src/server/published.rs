//! What the engine has published: the latest consistent lightmap state that subscribers,
//! exports and probes read, tile by tile, without ever waiting on the engine.
//!
//! A publication is whole: the engine thread writes every tile an update changed under one
//! write lock and bumps `seq`, so any reader sees the state between two whole updates
//! (invariant 5, docs/invariants.md). Tiles hold the dilated view (what `GET /lightmap/{page}.exr`
//! serves), computed per tile over a window with an apron as wide as the dilation, which
//! gives exactly the texels of the whole-page view.

use super::frame::{self, Payload};
use super::protocol::Encoding;
use crate::atlas::Atlas;
use crate::engine::ErrorEstimate;
use crate::lightmap::export::EXPORT_DILATION;
use crate::lightmap::{dilated, Lightmap, TileRef, TILE_SIZE};
use crate::scene::SceneState;
use std::collections::BTreeSet;
use std::sync::{Arc, OnceLock};

/// One published tile: its texels (the dilated view) and, once a subscriber asked for them,
/// their encodings. A tile's encodings are made once for every subscriber and every
/// publication it survives unchanged, not once per frame sent.
pub struct PublishedTile {
    pub texels: Vec<[f32; 3]>,
    payloads: [OnceLock<Payload>; 3],
}

impl PublishedTile {
    pub fn new(texels: Vec<[f32; 3]>) -> PublishedTile {
        PublishedTile {
            texels,
            payloads: Default::default(),
        }
    }

    /// The texels in `encoding`, encoded on first use.
    pub fn payload(&self, encoding: Encoding) -> &Payload {
        let slot = match encoding {
            Encoding::F32 => 0,
            Encoding::F16 => 1,
            Encoding::Rgbe => 2,
        };
        self.payloads[slot].get_or_init(|| frame::payload(encoding, &self.texels))
    }
}

impl std::ops::Deref for PublishedTile {
    type Target = [[f32; 3]];
    fn deref(&self) -> &[[f32; 3]] {
        &self.texels
    }
}

/// One page's published tiles.
#[derive(Clone)]
pub struct PublishedPage {
    pub width: u32,
    pub height: u32,
    pub tiles_x: u32,
    pub tiles_y: u32,
    /// Texels that are real samples (the rest are filled by dilation).
    valid: Vec<bool>,
    /// Per tile (row-major), its texels (row-major within the tile).
    pub tiles: Vec<Arc<PublishedTile>>,
    /// Per tile, the `seq` of the publication that last changed it.
    pub tile_seq: Vec<u64>,
    /// Per tile, the engine's error estimate (lx).
    pub tile_error: Vec<f32>,
}

/// Which texels of a page are real samples.
fn valid_texels(p: &crate::atlas::AtlasPage) -> Vec<bool> {
    p.texels
        .iter()
        .map(|t| t.as_ref().is_some_and(|t| !t.invalid))
        .collect()
}

impl PublishedPage {
    /// A page of an atlas with its tiles not computed yet.
    fn empty(p: &crate::atlas::AtlasPage) -> PublishedPage {
        let (tiles_x, tiles_y) = (p.width.div_ceil(TILE_SIZE), p.height.div_ceil(TILE_SIZE));
        let n = (tiles_x * tiles_y) as usize;
        PublishedPage {
            width: p.width,
            height: p.height,
            tiles_x,
            tiles_y,
            valid: valid_texels(p),
            tiles: (0..n)
                .map(|_| Arc::new(PublishedTile::new(Vec::new())))
                .collect(),
            tile_seq: vec![0; n],
            tile_error: vec![0.0; n],
        }
    }

    /// Texel rectangle of tile (x, y): origin and size.
    pub fn tile_rect(&self, x: u32, y: u32) -> (u32, u32, u32, u32) {
        let (x0, y0) = (x * TILE_SIZE, y * TILE_SIZE);
        (
            x0,
            y0,
            TILE_SIZE.min(self.width - x0),
            TILE_SIZE.min(self.height - y0),
        )
    }

    /// The whole page assembled from its tiles (row-major).
    pub fn assemble(&self) -> Vec<[f32; 3]> {
        let mut out = vec![[0.0; 3]; (self.width * self.height) as usize];
        for ty in 0..self.tiles_y {
            for tx in 0..self.tiles_x {
                let (x0, y0, w, h) = self.tile_rect(tx, ty);
                let t = &self.tiles[(ty * self.tiles_x + tx) as usize];
                for row in 0..h {
                    let dst = ((y0 + row) * self.width + x0) as usize;
                    out[dst..dst + w as usize]
                        .copy_from_slice(&t[(row * w) as usize..((row + 1) * w) as usize]);
                }
            }
        }
        out
    }
}

/// The published state.
#[derive(Clone)]
pub struct Published {
    /// Publication counter: every publication that changed a tile or the estimate.
    pub seq: u64,
    pub epoch: u64,
    pub pages: Vec<PublishedPage>,
    pub estimate: ErrorEstimate,
    pub scene: Arc<SceneState>,
    pub atlas: Arc<Atlas>,
    /// Journal length when published.
    pub journal_length: u64,
    /// Bumped when the pages change in number or size (pages added, a scene uploaded):
    /// subscribers are told the pages again.
    pub layout: u64,
    /// In a sharded bake, whether every shard had said it converged on `journal_length`
    /// records once the tiles it sent before were in this state.
    pub shards_settled: bool,
}

impl Published {
    /// The state of a lightmap, every tile computed.
    pub fn new(lightmap: &Lightmap, atlas: Arc<Atlas>, scene: Arc<SceneState>) -> Published {
        let pages = atlas.pages.iter().map(PublishedPage::empty).collect();
        let mut published = Published {
            seq: 0,
            epoch: scene.epoch.0,
            pages,
            estimate: ErrorEstimate::default(),
            scene,
            atlas,
            journal_length: 0,
            layout: 0,
            shards_settled: false,
        };
        let all: Vec<TileRef> = published
            .pages
            .iter()
            .enumerate()
            .flat_map(|(p, pg)| {
                (0..pg.tiles_y).flat_map(move |y| {
                    (0..pg.tiles_x).map(move |x| TileRef {
                        page: p as u32,
                        x,
                        y,
                    })
                })
            })
            .collect();
        for t in all {
            let v = published.tile_view(lightmap, t);
            let pg = &mut published.pages[t.page as usize];
            pg.tiles[(t.y * pg.tiles_x + t.x) as usize] = Arc::new(PublishedTile::new(v));
        }
        published
    }

    /// Takes a changed atlas ([`crate::atlas::dynamic`]): pages keep their size, so each
    /// keeps its tiles and takes the new validity mask; added pages come with empty tiles.
    /// The tiles whose texels changed are among the lightmap's dirty ones, and
    /// [`Published::refresh_tiles`] computes them with the new masks.
    pub fn follow_atlas(&mut self, atlas: Arc<Atlas>) {
        for (i, p) in atlas.pages.iter().enumerate() {
            match self.pages.get_mut(i) {
                Some(pg) => pg.valid = valid_texels(p),
                None => {
                    self.pages.push(PublishedPage::empty(p));
                    self.layout += 1;
                }
            }
        }
        self.atlas = atlas;
    }

    /// Dilated texels of one tile, from a window around it.
    fn tile_view(&self, lightmap: &Lightmap, t: TileRef) -> Vec<[f32; 3]> {
        let pg = &self.pages[t.page as usize];
        let acc = &lightmap.pages[t.page as usize];
        let (x0, y0, w, h) = pg.tile_rect(t.x, t.y);
        let apron = EXPORT_DILATION;
        let (wx0, wy0) = (x0.saturating_sub(apron), y0.saturating_sub(apron));
        let (wx1, wy1) = (
            (x0 + w + apron).min(pg.width),
            (y0 + h + apron).min(pg.height),
        );
        let (ww, wh) = (wx1 - wx0, wy1 - wy0);
        let scale = lightmap.scale as f64;
        let mut values = Vec::with_capacity((ww * wh) as usize);
        let mut valid = Vec::with_capacity((ww * wh) as usize);
        for y in wy0..wy1 {
            for x in wx0..wx1 {
                let i = (y * pg.width + x) as usize;
                values.push(acc.sums[i].map(|s| (s as f64 / scale) as f32));
                valid.push(pg.valid[i]);
            }
        }
        let window = dilated(&values, &valid, ww, wh, EXPORT_DILATION);
        let mut out = Vec::with_capacity((w * h) as usize);
        for y in y0..y0 + h {
            let row = ((y - wy0) * ww + (x0 - wx0)) as usize;
            out.extend_from_slice(&window[row..row + w as usize]);
        }
        out
    }

    /// Re-computes the tiles the lightmap changed (and their neighbours, whose dilated
    /// borders may read them); returns how many tiles' texels changed. Call
    /// [`Published::commit`] after to give the publication its number.
    pub fn refresh_tiles(
        &mut self,
        lightmap: &Lightmap,
        dirty: &[TileRef],
        next_seq: u64,
    ) -> usize {
        let mut near = BTreeSet::new();
        for t in dirty {
            let pg = &self.pages[t.page as usize];
            for dy in -1i64..=1 {
                for dx in -1i64..=1 {
                    let (x, y) = (t.x as i64 + dx, t.y as i64 + dy);
                    if x >= 0 && y >= 0 && x < pg.tiles_x as i64 && y < pg.tiles_y as i64 {
                        near.insert(TileRef {
                            page: t.page,
                            x: x as u32,
                            y: y as u32,
                        });
                    }
                }
            }
        }
        let mut changed = 0;
        for t in near {
            let v = self.tile_view(lightmap, t);
            let pg = &mut self.pages[t.page as usize];
            let i = (t.y * pg.tiles_x + t.x) as usize;
            let same = pg.tiles[i].len() == v.len()
                && pg.tiles[i]
                    .iter()
                    .zip(&v)
                    .all(|(a, b)| a.map(f32::to_bits) == b.map(f32::to_bits));
            if !same {
                pg.tiles[i] = Arc::new(PublishedTile::new(v));
                pg.tile_seq[i] = next_seq;
                changed += 1;
            }
        }
        changed
    }

    /// Sets the per-tile estimates (tiles not listed have none).
    pub fn set_tile_errors(&mut self, estimates: &[(TileRef, f32)]) {
        for p in &mut self.pages {
            p.tile_error.iter_mut().for_each(|e| *e = 0.0);
        }
        for (t, e) in estimates {
            if let Some(p) = self.pages.get_mut(t.page as usize) {
                if let Some(slot) = p.tile_error.get_mut((t.y * p.tiles_x + t.x) as usize) {
                    *slot = *e;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lightmap::export::page_view;

    /// Tiles computed over their windows are exactly the whole-page dilated view.
    #[test]
    fn tiles_equal_the_page_view() {
        let scene = crate::scene::demo::cornell();
        let state = scene.current().clone();
        let settings = crate::atlas::AtlasSettings {
            texels_per_metre: 40.0,
            page_size: 256,
            ..Default::default()
        };
        let atlas = Arc::new(Atlas::build(&state, &settings, None).unwrap());
        let mut lm = Lightmap::new(&atlas, 1.0);
        // A pattern with edges everywhere: every texel different.
        for (p, page) in atlas.pages.iter().enumerate() {
            let delta: Vec<[i64; 3]> = (0..(page.width * page.height) as i64)
                .map(|i| [i * 7 % 1000, i % 13, (i * i) % 17])
                .collect();
            lm.add_page_delta(p, &delta);
        }
        let published = Published::new(&lm, atlas.clone(), state);
        assert!(published.pages[0].tiles_x > 1);
        for (p, pg) in published.pages.iter().enumerate() {
            let whole = page_view(&lm, &atlas, p);
            let assembled = pg.assemble();
            assert!(whole == assembled, "page {p} differs from its tiles");
        }
    }
}
