//! What workers publish for a log named `KEY`:
//!
//! - `kiln.KEY.tiles.PAGE`: one message per changed tile, a *tile-sums* message: the tile's
//!   fixed-point accumulators exactly as its worker's lightmap holds them (so the front's
//!   lightmap is bit for bit one engine's), with headers `Kiln-Shard` (`I/N`) and
//!   `Kiln-Worker` (its process id: a restarted worker's tiles replace the dead one's) and
//!   `Kiln-Epoch` (the scene epoch of the state the tile belongs to);
//! - `kiln.KEY.status`: a [`Status`] (JSON) after the tiles of every state it reached.
//!
//! A tile-sums message, all little-endian: `KLTS`, u16 version 1, u16 0, u32 page, u16 tile
//! x, u16 tile y, u16 width, u16 height (the tile's texels in its row and column: smaller at
//! a page's right and bottom edges), then per texel row-major three i64 sums (R, G, B).

use crate::lightmap::{Lightmap, TileRef, TILE_SIZE};
use serde::{Deserialize, Serialize};

const MAGIC: &[u8; 4] = b"KLTS";
const HEADER_BYTES: usize = 20;

pub fn tiles_subject(key: &str, page: u32) -> String {
    format!("kiln.{key}.tiles.{page}")
}

pub fn status_subject(key: &str) -> String {
    format!("kiln.{key}.status")
}

/// One tile's fixed-point sums.
#[derive(Clone, Debug, PartialEq)]
pub struct TileSums {
    pub tile: TileRef,
    pub width: u32,
    pub height: u32,
    /// Row-major over the tile's texels.
    pub sums: Vec<[i64; 3]>,
}

impl TileSums {
    /// Tile `t` of `lightmap`.
    pub fn of(lightmap: &Lightmap, t: TileRef) -> TileSums {
        let page = &lightmap.pages[t.page as usize];
        let (x0, y0) = (t.x * TILE_SIZE, t.y * TILE_SIZE);
        let (width, height) = (
            TILE_SIZE.min(page.width - x0),
            TILE_SIZE.min(page.height - y0),
        );
        let mut sums = Vec::with_capacity((width * height) as usize);
        for y in y0..y0 + height {
            let row = (y * page.width + x0) as usize;
            sums.extend_from_slice(&page.sums[row..row + width as usize]);
        }
        TileSums {
            tile: t,
            width,
            height,
            sums,
        }
    }

    pub fn encode(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(HEADER_BYTES + self.sums.len() * 24);
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&1u16.to_le_bytes());
        out.extend_from_slice(&0u16.to_le_bytes());
        out.extend_from_slice(&self.tile.page.to_le_bytes());
        for v in [self.tile.x, self.tile.y, self.width, self.height] {
            out.extend_from_slice(&(v as u16).to_le_bytes());
        }
        for s in &self.sums {
            for c in s {
                out.extend_from_slice(&c.to_le_bytes());
            }
        }
        out
    }

    /// Reads a message [`TileSums::encode`] wrote; says what is wrong with anything else.
    pub fn decode(bytes: &[u8]) -> Result<TileSums, String> {
        if bytes.len() < HEADER_BYTES || &bytes[0..4] != MAGIC {
            return Err("not a tile-sums message (KLTS)".into());
        }
        let u16_at = |i: usize| u16::from_le_bytes([bytes[i], bytes[i + 1]]) as u32;
        if u16_at(4) != 1 {
            return Err(format!("tile-sums version {}", u16_at(4)));
        }
        let page = u32::from_le_bytes(bytes[8..12].try_into().unwrap());
        let (x, y, width, height) = (u16_at(12), u16_at(14), u16_at(16), u16_at(18));
        if width == 0 || height == 0 || width > TILE_SIZE || height > TILE_SIZE {
            return Err(format!("a tile of {width}×{height}"));
        }
        let n = (width * height) as usize;
        if bytes.len() != HEADER_BYTES + n * 24 {
            return Err(format!(
                "{} bytes for a {width}×{height} tile (want {})",
                bytes.len(),
                HEADER_BYTES + n * 24
            ));
        }
        let sums = bytes[HEADER_BYTES..]
            .chunks_exact(24)
            .map(|c| {
                let v = |k: usize| i64::from_le_bytes(c[8 * k..8 * k + 8].try_into().unwrap());
                [v(0), v(1), v(2)]
            })
            .collect();
        Ok(TileSums {
            tile: TileRef { page, x, y },
            width,
            height,
            sums,
        })
    }
}

/// A worker's state, published after the tiles of that state.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Status {
    /// Its shard: index, count.
    pub shard: [u32; 2],
    /// Its process id.
    pub worker: u32,
    /// The scene epoch it has applied.
    pub epoch: u64,
    /// The journal records it has applied.
    pub records: u64,
    /// Its tiles equal a fresh bake of that epoch.
    pub converged: bool,
    /// Texel-light pairs it has evaluated.
    pub evaluations: u64,
    /// The journal record of the snapshot it took its shard over from, if it did.
    #[serde(default)]
    pub resumed_from: Option<u64>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tile_sums_round_trip_and_refuse_what_is_not_one() {
        let t = TileSums {
            tile: TileRef {
                page: 2,
                x: 3,
                y: 1,
            },
            width: 2,
            height: 3,
            sums: (0..6).map(|i| [i, -i, i64::MAX - i]).collect(),
        };
        let bytes = t.encode();
        assert_eq!(TileSums::decode(&bytes).unwrap(), t);
        assert!(TileSums::decode(&bytes[..bytes.len() - 1]).is_err());
        assert!(TileSums::decode(b"KLTF").is_err());
        let mut wide = bytes.clone();
        wide[16] = 65;
        assert!(TileSums::decode(&wide).is_err());
    }
}
