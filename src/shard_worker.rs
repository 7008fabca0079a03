//! `kiln worker` (issue 20): one shard of a bake on another process or machine. It follows a
//! server's journal in NATS ([`crate::journal::nats`]) from its first record, bakes the scene
//! the log starts from through the same engine with the origin's settings, but accumulates
//! only its shard's tiles ([`crate::atlas::shard`]), and publishes them as they change:
//!
//! - `kiln.KEY.tiles.PAGE`: one binary tile frame per changed tile (`proto/tile-frame.md`,
//!   f32, so the values are the engine's exactly, undilated), headers `Kiln-Shard` (`I/N`),
//!   `Kiln-Worker` (its process id: a restarted worker's tiles replace all of the dead
//!   one's) and `Kiln-Epoch`;
//! - `kiln.KEY.status`: after every step and whenever it catches up, JSON
//!   `{"shard":[I,N],"worker","epoch","records","converged","evaluations"}`, published after the
//!   tiles of that state, so a subscriber holding every tile before a converged status of
//!   every shard holds the converged lightmap.
//!
//! Not built yet: the front server does not assemble these (it still bakes everything
//! itself), shards are assigned on the command line (no leases), and a restarted worker
//! bakes from the log's start (no snapshots).

use crate::accumulate::Backend;
use crate::atlas::shard::Shard;
use crate::engine::{Engine, StepBudget};
use crate::journal::nats;
use crate::server::frame::{self, FrameHeader};
use crate::server::protocol::Encoding;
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
    let mut published = 0u64;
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
            published += 1;
            let bytes = tile_frame(&engine, t, published);
            let mut headers = async_nats::HeaderMap::new();
            headers.insert("Kiln-Shard", shard_name.as_str());
            headers.insert("Kiln-Worker", worker.as_str());
            headers.insert("Kiln-Epoch", epoch.to_string().as_str());
            client
                .publish_with_headers(
                    format!("kiln.{}.tiles.{}", o.key, t.page),
                    headers,
                    bytes.into(),
                )
                .await
                .map_err(|e| WorkerError::Nats(e.to_string()))?;
        }
        let now = (follower.records, engine.converged());
        if told != Some(now) || !now.1 {
            let status = serde_json::json!({
                "shard": [o.shard.index, o.shard.count],
                "worker": std::process::id(),
                "epoch": epoch,
                "records": follower.records,
                "converged": now.1,
                "evaluations": engine.evaluations_by_object().iter().sum::<u64>(),
            });
            client
                .publish(format!("kiln.{}.status", o.key), status.to_string().into())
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

/// Tile `t` of the engine's lightmap as an f32 frame (undilated: its own texels only).
fn tile_frame(engine: &Engine, t: crate::lightmap::TileRef, seq: u64) -> Vec<u8> {
    let lm = engine.lightmap();
    let page = &lm.pages[t.page as usize];
    let size = crate::lightmap::TILE_SIZE;
    let (x0, y0) = (t.x * size, t.y * size);
    let (w, h) = (size.min(page.width - x0), size.min(page.height - y0));
    let mut texels = Vec::with_capacity((w * h) as usize);
    for y in y0..y0 + h {
        for x in x0..x0 + w {
            texels.push(lm.texel(t.page as usize, (y * page.width + x) as usize));
        }
    }
    frame::encode(
        &FrameHeader {
            encoding: Encoding::F32,
            flags: 0,
            page: t.page,
            tile_x: t.x as u16,
            tile_y: t.y as u16,
            tile_size: size as u16,
            width: w as u16,
            height: h as u16,
            seq,
            scale: 1.0,
        },
        &texels,
    )
}
