//! The front server of a sharded bake (`kiln serve --nats URL --shards N`): its engine
//! accumulates nothing ([`crate::atlas::shard::Shard::NOTHING`]) and takes every tile from
//! the workers' tile-sums messages ([`super::bus`]), so what it publishes, exports and
//! serves is the workers' lightmap, bit for bit one engine's. It counts as converged once
//! its own engine is and every shard has said it converged on every journaled record.

use super::bus::{self, Status, TileSums};
use crate::server::worker::Command;
use std::collections::BTreeMap;
use std::sync::Mutex;

/// What the front knows of its shards (written by the engine thread, in bus order).
#[derive(Debug)]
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

/// Subscribes to the workers of log `key` and hands their tiles and statuses to the engine
/// thread, in the order they were published (one subscription: a status comes after the
/// tiles its worker sent before it), until the bus closes.
pub async fn follow_workers(
    url: &str,
    key: &str,
    shared: std::sync::Arc<crate::server::worker::Shared>,
    engine: std::sync::mpsc::Sender<Command>,
) -> Result<(), String> {
    use futures_util::StreamExt;
    let client = async_nats::connect(url)
        .await
        .map_err(|e| format!("connecting to {url}: {e}"))?;
    let mut messages = client
        .subscribe(format!("kiln.{key}.>"))
        .await
        .map_err(|e| e.to_string())?;
    let (tiles, status) = (format!("kiln.{key}.tiles."), bus::status_subject(key));
    while let Some(m) = messages.next().await {
        let command = if m.subject.starts_with(tiles.as_str()) {
            match TileSums::decode(&m.payload) {
                Ok(t) => Command::ShardTiles { tiles: vec![t] },
                Err(e) => {
                    tracing::warn!("bus: {}: {e}", m.subject);
                    continue;
                }
            }
        } else if m.subject.as_str() == status {
            match serde_json::from_slice::<Status>(&m.payload) {
                Ok(status) => Command::ShardStatus { status },
                Err(e) => {
                    tracing::warn!("bus: {}: {e}", m.subject);
                    continue;
                }
            }
        } else {
            // The journal's own records, the leases.
            continue;
        };
        // Counted as queued, as the gate counts its commands (the engine thread counts down).
        shared
            .metrics
            .command_queue
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        if engine.send(command).is_err() {
            return Ok(());
        }
    }
    Ok(())
}
