//! Snapshots of a shard (issue 20): the converged fixed-point sums of every tile a shard
//! owns, with the journal record and epoch they hold, kept in the log's object store
//! (`kiln_KEY`, object `snapshot-I-of-N`). A worker that takes a shard over reads it, tracks
//! the bake up to that record without evaluating a texel
//! ([`Shard::NOTHING`]), takes the sums over ([`Engine::resume_shard`]) and bakes only
//! what the later records change: it replays the replicated part (paths, clusters) and skips
//! the sharded one (accumulation).
//!
//! The object, all little-endian: `KLSN`, u16 version 1, u16 0, u32 CRC-32 of the rest,
//! then the rest deflated: u32 length and a JSON [`Header`], then per tile a u32 length and
//! a tile-sums message ([`TileSums`]). Sums are small numbers in 64 bits (and texels
//! outside every chart are zero): deflate kept 45–47% of them on the cornell
//! (docs/benchmarks.md, "Sharded bake on NATS").

use super::bus::TileSums;
use crate::atlas::shard::Shard;
use crate::engine::Engine;
use serde::{Deserialize, Serialize};
use std::io::{Read, Write};

const MAGIC: &[u8; 4] = b"KLSN";

/// What a snapshot holds besides its tiles.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Header {
    /// Shard index, count.
    pub shard: [u32; 2],
    /// The journal records applied: the sums are the converged bake after record `records`.
    pub records: u64,
    /// The checksum of that record's edits (0 for none): a snapshot is taken up only by a
    /// worker that read the same record there, so one left from an older log of the same
    /// name is not.
    pub record_crc: u32,
    /// The scene epoch they were baked under.
    pub epoch: u64,
    /// Every page's width and height: a snapshot of another layout is refused.
    pub pages: Vec<[u32; 2]>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Snapshot {
    pub header: Header,
    pub tiles: Vec<TileSums>,
}

impl Snapshot {
    /// Every tile `engine` (a shard, converged after record `records`, whose edits' checksum
    /// is `record_crc`) owns.
    pub fn of(engine: &Engine, records: u64, record_crc: u32) -> Snapshot {
        let shard = engine.shard().expect("a snapshot is of a shard");
        let tiles = shard
            .tiles(engine.atlas())
            .into_iter()
            .map(|t| TileSums::of(engine.lightmap(), t))
            .collect();
        let pages = engine
            .atlas()
            .pages
            .iter()
            .map(|p| [p.width, p.height])
            .collect();
        Snapshot {
            header: Header {
                shard: [shard.index, shard.count],
                records,
                record_crc,
                epoch: engine.current_epoch().state.epoch.0,
                pages,
            },
            tiles,
        }
    }

    pub fn shard(&self) -> Result<Shard, String> {
        Shard::new(self.header.shard[0], self.header.shard[1])
    }

    /// Whether `engine`'s atlas has the pages this snapshot was taken on.
    pub fn fits(&self, engine: &Engine) -> Result<(), String> {
        let pages: Vec<[u32; 2]> = engine
            .atlas()
            .pages
            .iter()
            .map(|p| [p.width, p.height])
            .collect();
        if pages != self.header.pages {
            return Err(format!(
                "the snapshot's pages {:?} are not the log's {:?} at record {}",
                self.header.pages, pages, self.header.records
            ));
        }
        Ok(())
    }

    pub fn encode(&self) -> Vec<u8> {
        let mut body = flate2::write::DeflateEncoder::new(Vec::new(), flate2::Compression::fast());
        let header = serde_json::to_vec(&self.header).expect("a header serializes");
        let mut put = |bytes: &[u8]| {
            body.write_all(&(bytes.len() as u32).to_le_bytes())
                .and_then(|()| body.write_all(bytes))
                .expect("writing to memory")
        };
        put(&header);
        for t in &self.tiles {
            put(&t.encode());
        }
        let body = body.finish().expect("writing to memory");
        let mut out = Vec::with_capacity(12 + body.len());
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&1u16.to_le_bytes());
        out.extend_from_slice(&0u16.to_le_bytes());
        out.extend_from_slice(&crc32fast::hash(&body).to_le_bytes());
        out.extend_from_slice(&body);
        out
    }

    /// Reads what [`Snapshot::encode`] wrote; says what is wrong with anything else.
    pub fn decode(bytes: &[u8]) -> Result<Snapshot, String> {
        if bytes.len() < 12 || &bytes[0..4] != MAGIC {
            return Err("not a shard snapshot (KLSN)".into());
        }
        let version = u16::from_le_bytes([bytes[4], bytes[5]]);
        if version != 1 {
            return Err(format!("snapshot version {version}"));
        }
        let crc = u32::from_le_bytes(bytes[8..12].try_into().unwrap());
        let body = &bytes[12..];
        if crc32fast::hash(body) != crc {
            return Err("the snapshot's checksum does not match: it is damaged".into());
        }
        let mut plain = Vec::new();
        flate2::read::DeflateDecoder::new(body)
            .read_to_end(&mut plain)
            .map_err(|e| format!("the snapshot does not inflate: {e}"))?;
        let mut parts = Parts(&plain);
        let header: Header = serde_json::from_slice(parts.next()?.ok_or("no header")?)
            .map_err(|e| format!("the snapshot's header: {e}"))?;
        let mut tiles = Vec::new();
        while let Some(t) = parts.next()? {
            tiles.push(TileSums::decode(t)?);
        }
        Ok(Snapshot { header, tiles })
    }
}

/// Length-prefixed parts.
struct Parts<'a>(&'a [u8]);

impl<'a> Parts<'a> {
    fn next(&mut self) -> Result<Option<&'a [u8]>, String> {
        if self.0.is_empty() {
            return Ok(None);
        }
        if self.0.len() < 4 {
            return Err("the snapshot ends inside a length".into());
        }
        let n = u32::from_le_bytes(self.0[..4].try_into().unwrap()) as usize;
        if self.0.len() - 4 < n {
            return Err(format!("a part of {n} bytes runs past the snapshot's end"));
        }
        let (part, rest) = self.0[4..].split_at(n);
        self.0 = rest;
        Ok(Some(part))
    }
}

/// The object shard `shard`'s snapshot is kept as.
pub fn object_name(shard: Shard) -> String {
    format!("snapshot-{}-of-{}", shard.index, shard.count)
}

/// The object store of log `key` (the one its origin is in).
pub async fn store(
    js: &async_nats::jetstream::Context,
    key: &str,
) -> Result<async_nats::jetstream::object_store::ObjectStore, String> {
    js.get_object_store(format!("kiln_{key}"))
        .await
        .map_err(|e| format!("the object store of log {key}: {e}"))
}

/// Writes `snapshot` over the shard's last one; its size in bytes.
pub async fn put(
    store: &async_nats::jetstream::object_store::ObjectStore,
    snapshot: &Snapshot,
) -> Result<usize, String> {
    let shard = snapshot.shard()?;
    let bytes = snapshot.encode();
    let mut reader = bytes.as_slice();
    store
        .put(object_name(shard).as_str(), &mut reader)
        .await
        .map_err(|e| format!("writing {}: {e}", object_name(shard)))?;
    Ok(bytes.len())
}

/// Shard `shard`'s last snapshot, if there is one.
pub async fn get(
    store: &async_nats::jetstream::object_store::ObjectStore,
    shard: Shard,
) -> Result<Option<Snapshot>, String> {
    let name = object_name(shard);
    let Some(bytes) = crate::journal::nats::read_object(store, &name)
        .await
        .map_err(|e| e.to_string())?
    else {
        return Ok(None);
    };
    let snapshot = Snapshot::decode(&bytes).map_err(|e| format!("{name}: {e}"))?;
    if snapshot.header.shard != [shard.index, shard.count] {
        return Err(format!("{name} holds shard {:?}", snapshot.header.shard));
    }
    Ok(Some(snapshot))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lightmap::TileRef;

    fn sample() -> Snapshot {
        Snapshot {
            header: Header {
                shard: [1, 3],
                records: 7,
                record_crc: 0xdead_beef,
                epoch: 4,
                pages: vec![[100, 70]],
            },
            tiles: vec![
                TileSums {
                    tile: TileRef {
                        page: 0,
                        x: 1,
                        y: 0,
                    },
                    width: 36,
                    height: 64,
                    sums: (0..36 * 64).map(|i| [i, -i, i64::MAX - i]).collect(),
                },
                TileSums {
                    tile: TileRef {
                        page: 0,
                        x: 0,
                        y: 1,
                    },
                    width: 64,
                    height: 6,
                    sums: vec![[0; 3]; 64 * 6],
                },
            ],
        }
    }

    #[test]
    fn snapshots_round_trip_and_refuse_damage() {
        let s = sample();
        let bytes = s.encode();
        assert_eq!(Snapshot::decode(&bytes).unwrap(), s);
        let mut flipped = bytes.clone();
        let last = flipped.len() - 1;
        flipped[last] ^= 1;
        assert!(Snapshot::decode(&flipped).unwrap_err().contains("checksum"));
        assert!(Snapshot::decode(&bytes[..bytes.len() - 3]).is_err());
        assert!(Snapshot::decode(b"KLTS\x01\0\0\0\0\0\0\0").is_err());
        let mut later = bytes.clone();
        later[4] = 2;
        assert!(Snapshot::decode(&later).unwrap_err().contains("version 2"));
    }
}
