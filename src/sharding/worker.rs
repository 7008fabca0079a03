//! `kiln worker` (issue 20): one shard of a bake on another process or machine. It follows a
//! server's journal in NATS ([`crate::journal::nats`]) from its first record, bakes the scene
//! the log starts from through the same engine with the origin's settings, but accumulates
//! only its shard's tiles ([`crate::atlas::shard`]), and publishes them as they change, and
//! its [`Status`] after them ([`super::bus`]). The first time it converges it publishes every
//! tile of its shard, zero ones too, so what a worker that held the shard before left on a
//! front is replaced whole.
//!
//! Its shard is given (`--shard I/N`) or taken through a lease (`--shards N`,
//! [`super::lease`]): a worker waiting for a free shard takes over a dead one's. Not built
//! yet: a worker that takes a shard over bakes from the log's start (no snapshots).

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
    pub shard: Assignment,
    pub backend: Backend,
    pub budget: StepBudget,
    /// What it reports on `/healthz` and `/metrics`.
    pub state: std::sync::Arc<super::health::WorkerState>,
}

/// How a worker gets its shard.
#[derive(Clone, Copy, Debug)]
pub enum Assignment {
    /// This one (`--shard I/N`).
    Fixed(Shard),
    /// The first free one of `count`, held through a lease of `ttl` (`--shards N`).
    Leased { count: u32, ttl: Duration },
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
    #[error("{0}")]
    Lease(String),
}

/// How long a caught-up, converged worker waits before looking for new records.
const IDLE_POLL: Duration = Duration::from_millis(50);

/// Runs the worker until `stop` resolves (or an error, which its state then reports).
/// Waits for the log to exist.
pub async fn run(
    o: WorkerOptions,
    stop: impl std::future::Future<Output = ()>,
) -> Result<(), WorkerError> {
    let state = o.state.clone();
    let result = work(o, stop).await;
    if let Err(e) = &result {
        *state.failure.lock().unwrap() = Some(e.to_string());
    }
    result
}

async fn work(
    o: WorkerOptions,
    stop: impl std::future::Future<Output = ()>,
) -> Result<(), WorkerError> {
    use std::sync::atomic::Ordering::Relaxed;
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
    // Built before a lease is taken: building takes long, and a lease must be kept.
    let mut engine = Engine::new(scene, settings, o.backend.clone())?;
    let worker = std::process::id().to_string();
    let lease = match o.shard {
        Assignment::Fixed(_) => None,
        Assignment::Leased { count, ttl } => Some(
            super::lease::Lease::acquire(
                &async_nats::jetstream::new(client.clone()),
                &o.key,
                count,
                ttl,
                &worker,
            )
            .await
            .map_err(WorkerError::Lease)?,
        ),
    };
    let shard = match (&lease, o.shard) {
        (Some(l), _) => l.shard,
        (None, Assignment::Fixed(s)) => s,
        (None, Assignment::Leased { .. }) => unreachable!("a leased worker holds a lease"),
    };
    let lease = lease.map(super::lease::Lease::hold);
    engine.restrict_to(shard)?;
    *o.state.shard.lock().unwrap() = Some((shard.index, shard.count));
    let shard_name = format!("{}/{}", shard.index, shard.count);
    // Every tile of the shard goes out once, at the first convergence.
    let mut sent_whole = false;
    let mut told: Option<(u64, bool)> = None;
    tokio::pin!(stop);
    let result = loop {
        if let Some(why) = lease.as_ref().and_then(|l| l.lost()) {
            break Err(WorkerError::Lease(why));
        }
        for edits in follower.next_records().await? {
            for e in &edits {
                engine.apply(e)?;
            }
        }
        if !engine.converged() {
            engine.step(o.budget)?;
            o.state.steps.fetch_add(1, Relaxed);
        }
        let converged = engine.converged();
        let evaluations: u64 = engine.evaluations_by_object().iter().sum();
        let mut dirty = engine.take_dirty_tiles();
        if !sent_whole && converged {
            dirty = all_tiles(&engine);
            sent_whole = true;
        }
        // Only its own tiles: a relayout marks others too, which it holds at zero.
        let dirty: Vec<_> = dirty
            .into_iter()
            .filter(|t| {
                let width = engine.atlas().pages[t.page as usize].width;
                let tiles_x = width.div_ceil(crate::lightmap::TILE_SIZE);
                shard.owns(t.page, t.x, t.y, tiles_x)
            })
            .collect();
        let epoch = engine.current_epoch().state.epoch.0;
        for t in dirty {
            let mut headers = async_nats::HeaderMap::new();
            headers.insert("Kiln-Shard", shard_name.as_str());
            headers.insert("Kiln-Worker", worker.as_str());
            let bytes = TileSums::of(engine.lightmap(), t).encode();
            o.state.tiles_published.fetch_add(1, Relaxed);
            o.state
                .bytes_published
                .fetch_add(bytes.len() as u64, Relaxed);
            client
                .publish_with_headers(bus::tiles_subject(&o.key, t.page), headers, bytes.into())
                .await
                .map_err(|e| WorkerError::Nats(e.to_string()))?;
        }
        o.state.epoch.store(epoch, Relaxed);
        o.state.records.store(follower.records, Relaxed);
        o.state.converged.store(converged, Relaxed);
        o.state.evaluations.store(evaluations, Relaxed);
        let now = (follower.records, converged);
        if told != Some(now) || !now.1 {
            let status = Status {
                shard: [shard.index, shard.count],
                worker: std::process::id(),
                epoch,
                records: follower.records,
                converged: now.1,
                evaluations,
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
                _ = &mut stop => break Ok(()),
                _ = tokio::time::sleep(IDLE_POLL) => {}
            }
        } else if futures_util::FutureExt::now_or_never(&mut stop).is_some() {
            break Ok(());
        }
    };
    if let (Some(l), Ok(())) = (lease, &result) {
        l.release().await;
    }
    result
}

/// Every tile of every page.
fn all_tiles(engine: &Engine) -> Vec<crate::lightmap::TileRef> {
    let size = crate::lightmap::TILE_SIZE;
    let mut out = Vec::new();
    for (p, page) in engine.atlas().pages.iter().enumerate() {
        for y in 0..page.height.div_ceil(size) {
            for x in 0..page.width.div_ceil(size) {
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
