//! Texel shards (issue 20): which lightmap tiles an engine accumulates. Accumulation is an
//! exact integer sum per texel, and every pass visits only the atlas's [`TexelBlock`]s, so
//! an engine whose pages keep only the blocks of its tiles computes exactly those texels —
//! bit for bit what one engine computes there — and nothing else. Paths and clusters do not
//! depend on texels: every shard builds the same ones.
//!
//! [`TexelBlock`]: super::TexelBlock

use super::{Atlas, BLOCK_SIDE};
use crate::lightmap::TILE_SIZE;

/// Shard `index` of `count`: the tiles whose number, counted row-major on their page and
/// offset by the page's index, is `index` modulo `count`. Neighbouring tiles go to different
/// shards (neighbours cost alike, so the work spreads evenly), and pages the atlas gains
/// later are shared by the same rule.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shard {
    pub index: u32,
    pub count: u32,
}

// Blocks are cut from aligned 8 × 8 squares and tiles are aligned 64 × 64 ones: a block
// lies in exactly one tile.
const _: () = assert!(TILE_SIZE % BLOCK_SIDE == 0);

impl Shard {
    /// The shard that owns no tile: an engine that tracks the bake (scene, paths, clusters,
    /// what is baked, estimates) and accumulates nothing — the front server of a sharded
    /// bake, whose tiles come from its workers.
    pub const NOTHING: Shard = Shard { index: 0, count: 0 };

    /// Shard `index` of `count`, or why not (`count` at least 1, `index` below it).
    pub fn new(index: u32, count: u32) -> Result<Shard, String> {
        if count == 0 || index >= count {
            return Err(format!(
                "shard {index} of {count}: a shard is 0..count of count ≥ 1"
            ));
        }
        Ok(Shard { index, count })
    }

    /// Whether tile (x, y) of page `page` (`tiles_x` tiles a row) is this shard's.
    pub fn owns(&self, page: u32, x: u32, y: u32, tiles_x: u32) -> bool {
        self.count > 0
            && (y as u64 * tiles_x as u64 + x as u64 + page as u64) % self.count as u64
                == self.index as u64
    }

    /// Whether texel `index` of page `page` (of `width` texels a row) is this shard's.
    pub fn owns_texel(&self, page: u32, index: u32, width: u32) -> bool {
        let tiles_x = width.div_ceil(TILE_SIZE);
        self.owns(
            page,
            index % width / TILE_SIZE,
            index / width / TILE_SIZE,
            tiles_x,
        )
    }

    /// This shard's tiles on `atlas`, page by page, row-major.
    pub fn tiles(&self, atlas: &Atlas) -> Vec<crate::lightmap::TileRef> {
        let mut out = Vec::new();
        for (p, page) in atlas.pages.iter().enumerate() {
            let tiles_x = page.width.div_ceil(TILE_SIZE);
            for y in 0..page.height.div_ceil(TILE_SIZE) {
                for x in (0..tiles_x).filter(|&x| self.owns(p as u32, x, y, tiles_x)) {
                    out.push(crate::lightmap::TileRef {
                        page: p as u32,
                        x,
                        y,
                    });
                }
            }
        }
        out
    }

    /// Keeps only this shard's blocks on every page.
    pub fn restrict(&self, atlas: &mut Atlas) {
        for (p, page) in atlas.pages.iter_mut().enumerate() {
            let width = page.width;
            page.blocks.retain(|b| {
                b.texels
                    .first()
                    .is_none_or(|&t| self.owns_texel(p as u32, t, width))
            });
        }
    }
}
