//! The engine thread: owns the [`Engine`], applies the edits the gate ([`super::gate`])
//! accepted, answers probes, steps while anything is stale and publishes whole updates. It
//! never waits on a client: replies go out through one-shot channels and subscribers read the
//! published state.

use super::metrics::Metrics;
use super::protocol::ProbeSource;
use super::published::Published;
use crate::engine::{Engine, StepBudget};
use crate::scene::Edit;
use std::sync::atomic::Ordering::Relaxed;
use std::sync::mpsc::{Receiver, RecvTimeoutError, TryRecvError};
use std::sync::{Arc, RwLock};
use std::time::{Duration, Instant};
use tokio::sync::{oneshot, watch};

/// The engine's pacing and pause state.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Pacing {
    pub paused: bool,
    pub step_paths: u32,
    pub step_updates: u32,
    /// Whether steps keep whole states between old and new ([`Engine::set_seamless`]).
    pub seamless: bool,
}

impl Default for Pacing {
    /// Smaller steps than a bake's ([`crate::engine::StepBudget::default`]): a server
    /// publishes after every step, and a step of 16 updates resolves the first second after
    /// an edit into several whole states.
    fn default() -> Self {
        Pacing {
            paused: false,
            step_paths: 1 << 14,
            step_updates: 16,
            seamless: true,
        }
    }
}

/// Probe answer: lux per point, with the state it was taken on.
#[derive(Clone, Debug)]
pub struct ProbeAnswer {
    pub seq: u64,
    pub epoch: u64,
    pub lux: Vec<Option<[f32; 3]>>,
    /// Per point, why it has no value (None where it has one).
    pub reasons: Vec<Option<crate::engine::ProbeRefusal>>,
}

/// Work for the engine thread.
pub enum Command {
    /// Edits the gate validated and journaled: applied in order, they cannot fail.
    Apply {
        edits: Vec<Edit>,
    },
    Pacing {
        paused: Option<bool>,
        step_paths: Option<u32>,
        step_updates: Option<u32>,
        seamless: Option<bool>,
        reply: oneshot::Sender<Pacing>,
    },
    /// What a probe reads, taken between steps; it is evaluated elsewhere
    /// ([`super::probes`]), so a probe never holds up an edit.
    Probe {
        source: ProbeSource,
        reply: oneshot::Sender<super::probes::Snapshot>,
    },
    /// Tiles the workers of a sharded bake published ([`crate::sharding::front`]).
    ShardTiles {
        tiles: Vec<crate::sharding::bus::TileSums>,
    },
    /// A worker's status, after the tiles it sent before it (which may settle the state).
    ShardStatus {
        status: crate::sharding::bus::Status,
    },
    /// An uploaded scene's engine, which replaces this one (the gate journaled it).
    Load {
        engine: Box<Engine>,
        served: oneshot::Sender<()>,
    },
    Shutdown,
}

/// The shared side of the engine thread.
pub struct Shared {
    pub published: RwLock<Published>,
    pub seq: watch::Sender<u64>,
    pub metrics: Metrics,
    /// The epoch of the last edit the gate accepted (the engine may not have applied it yet).
    pub accepted_epoch: std::sync::atomic::AtomicU64,
    /// Edits in the journal.
    pub journal_length: std::sync::atomic::AtomicU64,
    pub health: super::health::Health,
    /// Whether the engine's updates are paused (by an operator or after a failure).
    pub paused: std::sync::atomic::AtomicBool,
    /// The shards of a sharded bake, whose workers accumulate the tiles (`--shards`).
    pub shards: Option<Arc<crate::sharding::front::Shards>>,
}

impl Shared {
    /// Converged, and with every accepted edit applied: the lightmap equals a fresh bake of
    /// the scene as the editors last left it. In a sharded bake, every shard too.
    pub fn settled(&self, p: &Published) -> bool {
        p.estimate.converged
            && p.epoch == self.accepted_epoch.load(Relaxed)
            && (self.shards.is_none() || p.shards_settled)
    }
}

/// Least time between two publications while the engine is stepping: a viewer gets up to
/// 30 states a second and tiles changed in between are coalesced into the next one.
const PUBLISH_INTERVAL: Duration = Duration::from_millis(33);

pub struct Worker {
    pub engine: Engine,
    pub shared: Arc<Shared>,
    pub pacing: Pacing,
    /// Steps fail after this many ([`super::ServeOptions::fail_engine_after_steps`]).
    pub fail_after_steps: Option<u64>,
    /// The engine's atlas version the published state holds.
    pub published_atlas: u64,
    /// Workers' tiles for pages the engine does not have yet (its edit not applied).
    pub early_tiles: Vec<crate::sharding::bus::TileSums>,
    /// Whether the shards were all converged at the last publication.
    pub shards_settled: bool,
}

impl Worker {
    /// One engine step, or the injected fault once its count of steps is reached.
    fn step(
        &mut self,
        budget: StepBudget,
    ) -> Result<crate::engine::UpdateReport, crate::engine::EngineError> {
        if let Some(n) = self.fail_after_steps {
            if self.shared.metrics.steps.load(Relaxed) >= n {
                // It stands in for a lost device.
                return Err(crate::accumulate::DeviceError::Readback(format!(
                    "injected fault after {n} steps (--fail-engine-after-steps)"
                ))
                .into());
            }
        }
        // Set at every step: an uploaded scene's engine takes it too.
        self.engine.set_seamless(self.pacing.seamless);
        self.engine.step(budget)
    }

    /// Runs until a `Shutdown` command or until every sender is gone.
    pub fn run(mut self, commands: Receiver<Command>) {
        let mut last_publish = Instant::now() - PUBLISH_INTERVAL;
        let mut rate_window = (Instant::now(), 0u64);
        // Something changed since the last publication (a step ran or an edit applied).
        let mut unpublished = true;
        loop {
            let busy = !self.pacing.paused && !self.engine.converged();
            // Take every waiting command before the next step: edits are never queued behind
            // more than one step. Idle, wait for the first, then take what else is waiting
            // (a sharded bake's tiles come in bursts: one publication for all of them).
            let mut waited = false;
            loop {
                let cmd = if busy || waited {
                    match commands.try_recv() {
                        Ok(c) => c,
                        Err(TryRecvError::Empty) => break,
                        Err(TryRecvError::Disconnected) => return,
                    }
                } else {
                    match commands.recv_timeout(Duration::from_millis(50)) {
                        Ok(c) => c,
                        Err(RecvTimeoutError::Timeout) => break,
                        Err(RecvTimeoutError::Disconnected) => return,
                    }
                };
                self.shared.metrics.command_queue.fetch_sub(1, Relaxed);
                match cmd {
                    Command::Shutdown => return,
                    Command::Load { engine, served } => {
                        self.load(*engine);
                        let _ = served.send(());
                        unpublished = true;
                    }
                    Command::Apply { edits } => {
                        for e in &edits {
                            if let Err(err) = self.engine.apply(e) {
                                // The gate accepted it on the same scene state: a bug, and
                                // the lightmap no longer follows the journal.
                                tracing::error!("an accepted edit failed to apply: {err}");
                                self.shared.health.set_diverged(err.to_string());
                            }
                        }
                        // Workers' tiles for pages this edit made.
                        let early = std::mem::take(&mut self.early_tiles);
                        self.write_tiles(early);
                        unpublished = true;
                    }
                    Command::ShardTiles { tiles } => {
                        self.write_tiles(tiles);
                        unpublished = true;
                    }
                    Command::ShardStatus { status } => {
                        if let Some(s) = &self.shared.shards {
                            s.status.lock().unwrap().insert(status.shard[0], status);
                        }
                        unpublished = true;
                    }
                    Command::Pacing {
                        paused,
                        step_paths,
                        step_updates,
                        seamless,
                        reply,
                    } => {
                        if let Some(p) = paused {
                            self.pacing.paused = p;
                            self.shared.paused.store(p, Relaxed);
                        }
                        if let Some(p) = step_paths {
                            self.pacing.step_paths = p;
                        }
                        if let Some(u) = step_updates {
                            self.pacing.step_updates = u;
                        }
                        if let Some(s) = seamless {
                            self.pacing.seamless = s;
                        }
                        let _ = reply.send(self.pacing);
                    }
                    Command::Probe { source, reply } => {
                        let p = self.shared.published.read().unwrap();
                        let job = match source {
                            ProbeSource::Lights => {
                                super::probes::Job::Lights(self.engine.light_probe())
                            }
                            // The published views (what subscribers see), on this epoch's
                            // surfaces.
                            ProbeSource::Lightmap => {
                                super::probes::Job::Lightmap(crate::engine::LightmapProbe::new(
                                    p.pages.iter().map(|pg| pg.assemble()).collect(),
                                    p.atlas.clone(),
                                    self.engine.current_epoch().clone(),
                                ))
                            }
                        };
                        let _ = reply.send(super::probes::Snapshot {
                            seq: p.seq,
                            epoch: self.engine.epoch().0,
                            job,
                        });
                    }
                }
                waited = true;
            }
            let mut stepped = false;
            if !self.pacing.paused && !self.engine.converged() {
                let t = Instant::now();
                let budget = StepBudget {
                    paths: self.pacing.step_paths as usize,
                    updates: self.pacing.step_updates as usize,
                };
                match self.step(budget) {
                    Ok(r) => {
                        self.shared.health.set_engine_failure(None);
                        let m = &self.shared.metrics;
                        m.steps.fetch_add(1, Relaxed);
                        m.node_updates.fetch_add(r.updates, Relaxed);
                        m.step_seconds.observe(t.elapsed().as_secs_f64());
                        rate_window.1 += r.updates;
                        stepped = true;
                    }
                    Err(e) => {
                        // A backend failure: stop stepping rather than spin; the state is
                        // whole (a failed step applies nothing) and edits still journal.
                        tracing::error!("engine step failed: {e}; updates paused");
                        self.shared.health.set_engine_failure(Some(e.to_string()));
                        self.pacing.paused = true;
                        self.shared.paused.store(true, Relaxed);
                    }
                }
            }
            let elapsed = rate_window.0.elapsed().as_secs_f64();
            if elapsed >= 1.0 {
                self.shared
                    .metrics
                    .update_rate
                    .set(rate_window.1 as f64 / elapsed);
                rate_window = (Instant::now(), 0);
            }
            unpublished |= stepped;
            // While stepping, at most one publication per interval; once at rest, at once.
            let at_rest = !stepped;
            if unpublished && (at_rest || last_publish.elapsed() >= PUBLISH_INTERVAL) {
                self.publish();
                unpublished = false;
                last_publish = Instant::now();
            }
        }
    }

    /// Writes workers' tiles into the lightmap; those for pages it lacks wait for the edit
    /// that makes them (at most a few thousand: a worker cannot run far ahead of the
    /// journal the gate writes before this thread applies it).
    fn write_tiles(&mut self, tiles: Vec<crate::sharding::bus::TileSums>) {
        for t in tiles {
            if !self.engine.write_tile(&t) {
                if self.early_tiles.len() >= 4096 {
                    self.early_tiles.remove(0);
                }
                self.early_tiles.push(t);
            }
        }
    }

    /// Serves `engine` from now on: the published state becomes its lightmap, every tile of
    /// it new in the next publication and the page layout told anew (`pages`).
    fn load(&mut self, engine: Engine) {
        self.engine = engine;
        self.published_atlas = self.engine.atlas_version();
        let _ = self.engine.take_dirty_tiles();
        let mut p = self.shared.published.write().unwrap();
        let mut fresh = Published::new(
            self.engine.lightmap(),
            Arc::new(self.engine.atlas().clone()),
            self.engine.scene().current().clone(),
        );
        fresh.seq = p.seq + 1;
        fresh.layout = p.layout + 1;
        for pg in &mut fresh.pages {
            pg.tile_seq.iter_mut().for_each(|s| *s = fresh.seq);
        }
        fresh.estimate = self.engine.estimate_with_tiles().0;
        fresh.journal_length = self.shared.journal_length.load(Relaxed);
        *p = fresh;
        let seq = p.seq;
        drop(p);
        self.shared.metrics.publications.fetch_add(1, Relaxed);
        self.shared.seq.send_replace(seq);
    }

    /// Publishes the lightmap's changed tiles and the estimate; true when anything changed.
    fn publish(&mut self) -> bool {
        let dirty = self.engine.take_dirty_tiles();
        let (estimate, tile_errors) = self.engine.estimate_with_tiles();
        let state = self.engine.scene().current().clone();
        let journal_length = self.shared.journal_length.load(Relaxed);
        let atlas = (self.engine.atlas_version() != self.published_atlas)
            .then(|| Arc::new(self.engine.atlas().clone()));
        let mut p = self.shared.published.write().unwrap();
        if let Some(atlas) = atlas {
            p.follow_atlas(atlas);
            self.published_atlas = self.engine.atlas_version();
        }
        let next = p.seq + 1;
        let changed = p.refresh_tiles(self.engine.lightmap(), &dirty, next);
        // A sharded bake settles when its last shard says so, which may change no tile.
        let shards_settled = self
            .shared
            .shards
            .as_ref()
            .is_some_and(|s| s.converged(journal_length));
        if changed == 0
            && p.estimate == estimate
            && p.epoch == state.epoch.0
            && p.journal_length == journal_length
            && shards_settled == self.shards_settled
        {
            return false;
        }
        self.shards_settled = shards_settled;
        p.shards_settled = shards_settled;
        p.seq = next;
        let next_epoch = state.epoch.0;
        p.epoch = next_epoch;
        p.scene = state;
        p.estimate = estimate;
        p.journal_length = journal_length;
        p.set_tile_errors(&tile_errors);
        drop(p);
        let m = &self.shared.metrics;
        m.publications.fetch_add(1, Relaxed);
        m.invalid_flux.set(estimate.invalid_flux);
        m.relative_invalid_flux.set(estimate.relative);
        m.rms_lux.set(estimate.rms_lux);
        m.pending_updates
            .store(estimate.pending_updates as u64, Relaxed);
        let settled = estimate.converged
            && next_epoch == self.shared.accepted_epoch.load(Relaxed)
            && (self.shared.shards.is_none() || shards_settled);
        m.converged.store(settled as u64, Relaxed);
        self.shared.seq.send_replace(next);
        true
    }
}
