//! The front server of a sharded bake (`kiln serve --nats URL --shards N`): its engine
//! accumulates nothing ([`crate::atlas::shard::Shard::NOTHING`]) and takes every tile from
//! the workers' tile-sums messages ([`super::bus`]), so what it publishes, exports and
//! serves is the workers' lightmap, bit for bit one engine's. It counts as converged once
//! its own engine is and every shard has said it converged on every journaled record.

use super::bus::{self, Status, TileSums};
use crate::server::worker::Command;
use std::collections::BTreeMap;
use std::sync::Mutex;

/// What the front knows of its shards.
#[derive(Debug, Default)]
pub struct Shards {
    /// How many shards the bake is cut into.
    pub count: u32,
    /// Each shard's last status.
    pub status: Mutex<BTreeMap<u32, Status>>,
}

impl Shards {
    pub fn new(count: u32) -> Shards {
        Shards {
            count,
            status: Mutex::default(),
        }
    }

    /// Whether every shard has converged with `records` journal records applied.
    pub fn converged(&self, records: u64) -> bool {
        let status = self.status.lock().unwrap();
        status.len() as u32 == self.count
            && status
                .values()
                .all(|s| s.converged && s.records == records && s.shard[1] == self.count)
    }
}

/// Subscribes to the workers of log `key` and hands their tiles to the engine thread
/// (`Command::ShardTiles`) and their statuses to `shards`, until the bus closes.
pub async fn follow_workers(
    url: &str,
    key: &str,
    shards: std::sync::Arc<Shards>,
    engine: std::sync::mpsc::Sender<Command>,
) -> Result<(), String> {
    use futures_util::StreamExt;
    let client = async_nats::connect(url)
        .await
        .map_err(|e| format!("connecting to {url}: {e}"))?;
    let mut tiles = client
        .subscribe(bus::all_tiles_subject(key))
        .await
        .map_err(|e| e.to_string())?;
    let mut status = client
        .subscribe(bus::status_subject(key))
        .await
        .map_err(|e| e.to_string())?;
    // A worker's process: its tiles stand until another process of its shard publishes.
    loop {
        tokio::select! {
            m = tiles.next() => {
                let Some(m) = m else { return Ok(()) };
                match TileSums::decode(&m.payload) {
                    Ok(t) => {
                        if engine.send(Command::ShardTiles { tiles: vec![t] }).is_err() {
                            return Ok(());
                        }
                    }
                    Err(e) => tracing::warn!("bus: {}: {e}", m.subject),
                }
            }
            m = status.next() => {
                let Some(m) = m else { return Ok(()) };
                match serde_json::from_slice::<Status>(&m.payload) {
                    Ok(s) => {
                        shards.status.lock().unwrap().insert(s.shard[0], s);
                        // Wakes the engine thread to publish the settled state.
                        let _ = engine.send(Command::ShardTiles { tiles: Vec::new() });
                    }
                    Err(e) => tracing::warn!("bus: {}: {e}", m.subject),
                }
            }
        }
    }
}
