//! `kiln worker` (issue 20): one shard of a bake on another process or machine. It follows a
//! server's journal in NATS ([`crate::journal::nats`]) from its first record, bakes the scene
//! the log starts from through the same engine with the origin's settings, but accumulates
//! only its shard's tiles ([`crate::atlas::shard`]), and publishes them as they change, and
//! its [`Status`] after them ([`super::bus`]).
//!
//! Not built yet: shards are assigned on the command line (no leases), and a restarted
//! worker bakes from the log's start (no snapshots).

use super::bus::{self, Status, TileSums};
use crate::accumulate::Backend;
use crate::atlas::shard::Shard;
use crate::engine::{Engine, StepBudget};
use crate::journal::nats;
use std::time::Duration;

/// What a worker runs with.
pub struct WorkerOptions {
    pub url: String,
    /// The log's name (`--nats-log` of the server).
    pub key: String,
    pub shard: Shard,
    pub backend: Backend,
    pub budget: StepBudget,
}

/// Why a worker stopped.
#[derive(Debug, thiserror::Error)]
pub enum WorkerError {
    #[error(transparent)]
    Journal(#[from] crate::journal::JournalError),
    #[error("the log's scene: {0}")]
    Scene(String),
    #[error(transparent)]
    Settings(#[from] crate::settings::SettingsError),
    #[error(transparent)]
    Engine(#[from] crate::engine::EngineError),
    #[error("a logged edit does not apply: {0}")]
    Edit(#[from] crate::scene::EditError),
    #[error("NATS: {0}")]
    Nats(String),
}

/// How long a caught-up, converged worker waits before looking for new records.
const IDLE_POLL: Duration = Duration::from_millis(50);

/// Runs the worker until `stop` resolves (or an error). Waits for the log to exist.
pub async fn run(
    o: WorkerOptions,
    stop: impl std::future::Future<Output = ()>,
) -> Result<(), WorkerError> {
    let (origin, scene_bytes, mut follower) = loop {
        if let Some(f) = nats::follow(&o.url, &o.key).await? {
            break f;
        }
        tokio::time::sleep(IDLE_POLL).await;
    };
    let client = async_nats::connect(o.url.as_str())
        .await
        .map_err(|e| WorkerError::Nats(format!("connecting to {}: {e}", o.url)))?;
    let settings = crate::settings::BakeSettings::from_origin_text(&origin.settings)?;
    let scene = origin
        .scene(scene_bytes.as_deref())
        .map_err(WorkerError::Scene)?;
    let mut engine = Engine::new(scene, settings, o.backend.clone())?;
    engine.restrict_to(o.shard)?;
    let shard_name = format!("{}/{}", o.shard.index, o.shard.count);
    let worker = std::process::id().to_string();
    let mut told: Option<(u64, bool)> = None;
    tokio::pin!(stop);
    loop {
        for edits in follower.next_records().await? {
            for e in &edits {
                engine.apply(e)?;
            }
        }
        let converged = engine.converged();
        if !converged {
            engine.step(o.budget)?;
        }
        // Only its own tiles: a relayout marks others too, which it holds at zero.
        let dirty: Vec<_> = engine
            .take_dirty_tiles()
            .into_iter()
            .filter(|t| {
                let width = engine.atlas().pages[t.page as usize].width;
                let tiles_x = width.div_ceil(crate::lightmap::TILE_SIZE);
                o.shard.owns(t.page, t.x, t.y, tiles_x)
            })
            .collect();
        let epoch = engine.current_epoch().state.epoch.0;
        for t in dirty {
            let mut headers = async_nats::HeaderMap::new();
            headers.insert("Kiln-Shard", shard_name.as_str());
            headers.insert("Kiln-Worker", worker.as_str());
            client
                .publish_with_headers(
                    bus::tiles_subject(&o.key, t.page),
                    headers,
                    TileSums::of(engine.lightmap(), t).encode().into(),
                )
                .await
                .map_err(|e| WorkerError::Nats(e.to_string()))?;
        }
        let now = (follower.records, engine.converged());
        if told != Some(now) || !now.1 {
            let status = Status {
                shard: [o.shard.index, o.shard.count],
                worker: std::process::id(),
                epoch,
                records: follower.records,
                converged: now.1,
                evaluations: engine.evaluations_by_object().iter().sum(),
            };
            client
                .publish(
                    bus::status_subject(&o.key),
                    serde_json::to_vec(&status)
                        .expect("a status serializes")
                        .into(),
                )
                .await
                .map_err(|e| WorkerError::Nats(e.to_string()))?;
            client
                .flush()
                .await
                .map_err(|e| WorkerError::Nats(e.to_string()))?;
            told = Some(now);
        }
        if now.1 {
            tokio::select! {
                _ = &mut stop => return Ok(()),
                _ = tokio::time::sleep(IDLE_POLL) => {}
            }
        } else if futures_util::FutureExt::now_or_never(&mut stop).is_some() {
            return Ok(());
        }
    }
}
