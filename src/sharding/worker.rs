//! `kiln worker` (issue 20): one shard of a bake on another process or machine. It follows a
//! server's journal in NATS ([`crate::journal::nats`]) from its first record, bakes the scene
//! the log starts from through the same engine with the origin's settings, but accumulates
//! only its shard's tiles ([`crate::atlas::shard`]), and publishes them as they change, and
//! its [`Status`] after them ([`super::bus`]). The first time it converges it publishes every
//! tile of its shard, zero ones too, so what a worker that held the shard before left on a
//! front is replaced whole.
//!
//! Its shard is given (`--shard I/N`) or taken through a lease (`--shards N`,
//! [`super::lease`]): a worker waiting for a free shard takes over a dead one's. Every so
//! often, converged, it writes its shard's sums as a [`super::snapshot`]; a worker that takes
//! the shard over starts from the last one and bakes only what the later records change. A
//! snapshot that does not fit the log (damaged, of another log, of another layout) is
//! logged and passed over: the shard is then baked from the log's start.

use super::bus::{self, Status, TileSums};
use super::snapshot::{self, Snapshot};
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
    /// How often at most a converged worker writes a snapshot of its shard; None: never.
    pub snapshot_every: Option<Duration>,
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
    #[error("{0}")]
    Snapshot(String),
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
    let scene = || {
        origin
            .scene(scene_bytes.as_deref())
            .map_err(WorkerError::Scene)
    };
    // Built before a lease is taken: building takes long, and a lease must be kept.
    let mut engine = Engine::new(scene()?, settings.clone(), o.backend.clone())?;
    let worker = std::process::id().to_string();
    let js = async_nats::jetstream::new(client.clone());
    let lease = match o.shard {
        Assignment::Fixed(_) => None,
        Assignment::Leased { count, ttl } => Some(
            super::lease::Lease::acquire(&js, &o.key, count, ttl, &worker)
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
    *o.state.shard.lock().unwrap() = Some((shard.index, shard.count));
    let store = snapshot::store(&js, &o.key)
        .await
        .map_err(WorkerError::Snapshot)?;
    let last = match snapshot::get(&store, shard).await {
        Ok(last) => last,
        Err(why) => {
            tracing::warn!("{why}: the shard is baked from the log's start");
            None
        }
    };
    let mut resumed_from = None;
    if let Some(last) = last {
        match resume(&mut engine, &mut follower, shard, &last, o.budget).await {
            Ok(()) => resumed_from = Some(last.header.records),
            Err(why) => {
                tracing::warn!(
                    "{} does not resume: {why}; the shard is baked from the log's start",
                    snapshot::object_name(shard)
                );
                // The scene is read again from the origin only on this rare path.
                engine = Engine::new(scene()?, settings, o.backend.clone())?;
                follower = nats::follow(&o.url, &o.key)
                    .await?
                    .ok_or_else(|| WorkerError::Nats(format!("log {} is gone", o.key)))?
                    .2;
            }
        }
    }
    if resumed_from.is_none() {
        engine.restrict_to(shard)?;
    }
    *o.state.resumed_from.lock().unwrap() = resumed_from;
    // (journal record, when) of the last snapshot written or resumed from.
    let mut snapshotted = resumed_from.map(|r| (r, std::time::Instant::now()));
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
            dirty = shard.tiles(engine.atlas());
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
        let epoch_text = epoch.to_string();
        for t in dirty {
            let mut headers = async_nats::HeaderMap::new();
            headers.insert("Kiln-Shard", shard_name.as_str());
            headers.insert("Kiln-Worker", worker.as_str());
            headers.insert("Kiln-Epoch", epoch_text.as_str());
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
                resumed_from,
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
        if converged {
            write_snapshot(&o, &engine, &follower, &store, &mut snapshotted).await;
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

/// Tracks the bake as [`crate::atlas::shard::Shard::NOTHING`] up to `last`'s journal record,
/// converges there (paths, clusters, no texel) and takes `last`'s sums over as `shard`. On
/// an error the engine and follower are spent: the caller starts again without it.
async fn resume(
    engine: &mut Engine,
    follower: &mut nats::Follower,
    shard: Shard,
    last: &Snapshot,
    budget: StepBudget,
) -> Result<(), String> {
    let record = last.header.records;
    engine
        .restrict_to(Shard::NOTHING)
        .map_err(|e| e.to_string())?;
    for edits in follower
        .records_through(record)
        .await
        .map_err(|e| e.to_string())?
    {
        for e in &edits {
            engine.apply(e).map_err(|e| e.to_string())?;
        }
    }
    if follower.records != record {
        return Err(format!(
            "it holds record {record}, and the log has {}",
            follower.records
        ));
    }
    if follower.last_crc != last.header.record_crc {
        return Err(format!(
            "record {record} of the log is not the one it was taken after (another log of \
             the same name)"
        ));
    }
    while !engine.converged() {
        engine.step(budget).map_err(|e| e.to_string())?;
    }
    last.fits(engine)?;
    engine
        .resume_shard(shard, &last.tiles)
        .map_err(|e| e.to_string())
}

/// Writes the shard's snapshot when it is due: `engine` converged on a record past the last
/// snapshot's, at least `snapshot_every` after it. A failure is logged, not fatal: the
/// shard is then only slower to take over.
async fn write_snapshot(
    o: &WorkerOptions,
    engine: &Engine,
    follower: &nats::Follower,
    store: &async_nats::jetstream::object_store::ObjectStore,
    snapshotted: &mut Option<(u64, std::time::Instant)>,
) {
    use std::sync::atomic::Ordering::Relaxed;
    let Some(every) = o.snapshot_every else {
        return;
    };
    if snapshotted.is_some_and(|(r, at)| r == follower.records || at.elapsed() < every) {
        return;
    }
    let last = Snapshot::of(engine, follower.records, follower.last_crc);
    match snapshot::put(store, &last).await {
        Ok(bytes) => {
            o.state.snapshots_written.fetch_add(1, Relaxed);
            o.state.snapshot_record.store(follower.records, Relaxed);
            o.state.snapshot_bytes.store(bytes as u64, Relaxed);
        }
        Err(why) => tracing::warn!("snapshot not written: {why}"),
    }
    *snapshotted = Some((follower.records, std::time::Instant::now()));
}
