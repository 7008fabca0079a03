//! The engine thread: owns the [`Engine`] and the journal, takes commands from connections,
//! steps while anything is stale and publishes whole updates. It never waits on a client:
//! replies go out through one-shot channels and subscribers read the published state.

use super::metrics::Metrics;
use super::protocol::{Created, ErrorCode, Limits, ProbeSource, ProtocolError};
use super::published::Published;
use crate::engine::{Engine, StepBudget};
use crate::journal::Journal;
use crate::scene::{Edit, SceneState};
use glam::Vec3;
use std::sync::atomic::Ordering::Relaxed;
use std::sync::mpsc::{Receiver, RecvTimeoutError, TryRecvError};
use std::sync::{Arc, RwLock};
use std::time::{Duration, Instant};
use tokio::sync::{oneshot, watch};

/// What an accepted edit batch made.
#[derive(Clone, Debug)]
pub struct Accepted {
    pub epoch: u64,
    pub journal_length: u64,
    pub created: Created,
}

/// The engine's pacing and pause state.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Pacing {
    pub paused: bool,
    pub step_paths: u32,
    pub step_updates: u32,
}

/// Probe answer: lux per point, with the state it was taken on.
#[derive(Clone, Debug)]
pub struct ProbeAnswer {
    pub seq: u64,
    pub epoch: u64,
    pub lux: Vec<Option<[f32; 3]>>,
}

/// Work for the engine thread.
pub enum Command {
    Edits {
        edits: Vec<Edit>,
        /// Prefix of the field names in errors: `edit` or `edits`.
        field: &'static str,
        reply: oneshot::Sender<Result<Accepted, ProtocolError>>,
    },
    Pacing {
        paused: Option<bool>,
        step_paths: Option<u32>,
        step_updates: Option<u32>,
        reply: oneshot::Sender<Pacing>,
    },
    Probe {
        points: Vec<(Vec3, Vec3)>,
        source: ProbeSource,
        reply: oneshot::Sender<ProbeAnswer>,
    },
    Shutdown,
}

/// The shared side of the engine thread.
pub struct Shared {
    pub published: RwLock<Published>,
    pub seq: watch::Sender<u64>,
    pub metrics: Metrics,
}

/// Least time between two publications while the engine is stepping: a viewer gets up to
/// 30 states a second and tiles changed in between are coalesced into the next one.
const PUBLISH_INTERVAL: Duration = Duration::from_millis(33);

pub struct Worker {
    pub engine: Engine,
    pub journal: Option<Journal>,
    pub shared: Arc<Shared>,
    pub pacing: Pacing,
    pub limits: Limits,
}

impl Worker {
    /// Runs until a `Shutdown` command or until every sender is gone.
    pub fn run(mut self, commands: Receiver<Command>) {
        let mut last_publish = Instant::now() - PUBLISH_INTERVAL;
        let mut rate_window = (Instant::now(), 0u64);
        // Something changed since the last publication (a step ran or an edit applied).
        let mut unpublished = true;
        loop {
            let busy = !self.pacing.paused && !self.engine.converged();
            // Take every waiting command before the next step: edits are never queued behind
            // more than one step.
            loop {
                let cmd = if busy {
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
                    Command::Edits {
                        edits,
                        field,
                        reply,
                    } => {
                        let t = Instant::now();
                        let result = self.edit(&edits, field);
                        unpublished |= result.is_ok();
                        let m = &self.shared.metrics;
                        match &result {
                            Ok(_) => m.edits_accepted.fetch_add(edits.len() as u64, Relaxed),
                            Err(_) => m.edits_rejected.fetch_add(edits.len() as u64, Relaxed),
                        };
                        m.edit_apply_seconds.observe(t.elapsed().as_secs_f64());
                        let _ = reply.send(result);
                    }
                    Command::Pacing {
                        paused,
                        step_paths,
                        step_updates,
                        reply,
                    } => {
                        if let Some(p) = paused {
                            self.pacing.paused = p;
                        }
                        if let Some(p) = step_paths {
                            self.pacing.step_paths = p;
                        }
                        if let Some(u) = step_updates {
                            self.pacing.step_updates = u;
                        }
                        let _ = reply.send(self.pacing);
                    }
                    Command::Probe {
                        points,
                        source,
                        reply,
                    } => {
                        let lux = match source {
                            ProbeSource::Lights => self
                                .engine
                                .probe_lights(&points)
                                .into_iter()
                                .map(|v| Some(v.to_array()))
                                .collect(),
                            ProbeSource::Lightmap => self
                                .engine
                                .probe_lightmap(&points)
                                .into_iter()
                                .map(|v| v.map(|v| v.to_array()))
                                .collect(),
                        };
                        let p = self.shared.published.read().unwrap();
                        let _ = reply.send(ProbeAnswer {
                            seq: p.seq,
                            epoch: self.engine.epoch().0,
                            lux,
                        });
                    }
                }
                if busy {
                    continue;
                }
                // Idle: one command at a time, then look at the engine again.
                break;
            }
            let mut stepped = false;
            if !self.pacing.paused && !self.engine.converged() {
                let t = Instant::now();
                let budget = StepBudget {
                    paths: self.pacing.step_paths as usize,
                    updates: self.pacing.step_updates as usize,
                };
                match self.engine.step(budget) {
                    Ok(r) => {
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
                        self.pacing.paused = true;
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

    /// Validates a batch on a copy of the scene, journals it, then applies it. All or none.
    fn edit(&mut self, edits: &[Edit], field: &'static str) -> Result<Accepted, ProtocolError> {
        let name = |i: usize, f: &str| {
            if field == "edit" {
                format!("edit.{f}")
            } else {
                format!("edits[{i}].{f}")
            }
        };
        if edits.len() > self.limits.max_batch_edits {
            return Err(ProtocolError::field(
                ErrorCode::LimitExceeded,
                field,
                format!(
                    "{} edits in one batch; the limit is {}",
                    edits.len(),
                    self.limits.max_batch_edits
                ),
            ));
        }
        for (i, e) in edits.iter().enumerate() {
            if let Edit::AddMesh { indices, .. } = e {
                if indices.len() / 3 > self.limits.max_mesh_triangles {
                    return Err(ProtocolError::field(
                        ErrorCode::LimitExceeded,
                        name(i, "indices"),
                        format!(
                            "{} triangles; this server takes meshes of at most {}",
                            indices.len() / 3,
                            self.limits.max_mesh_triangles
                        ),
                    ));
                }
            }
        }
        let before = self.engine.scene().current().clone();
        let mut trial = self.engine.scene().clone();
        for (i, e) in edits.iter().enumerate() {
            trial.apply(e).map_err(|err| {
                let code = if err.unknown_id {
                    ErrorCode::UnknownId
                } else {
                    ErrorCode::InvalidEdit
                };
                ProtocolError::field(code, name(i, &err.field), err.message)
            })?;
        }
        let mut journal_length = 0;
        if let Some(j) = &mut self.journal {
            let t = Instant::now();
            j.append(edits).map_err(|e| {
                tracing::error!("journal: {e}");
                ProtocolError::new(
                    ErrorCode::Internal,
                    format!("the edit could not be journaled, nothing changed: {e}"),
                )
            })?;
            self.shared
                .metrics
                .journal_sync_seconds
                .observe(t.elapsed().as_secs_f64());
            journal_length = j.len();
        }
        let mut epoch = self.engine.epoch().0;
        for e in edits {
            // Cannot fail: the same edits were just accepted by the same scene state.
            epoch = self
                .engine
                .apply(e)
                .map_err(|err| ProtocolError::new(ErrorCode::Internal, err.to_string()))?
                .0;
        }
        Ok(Accepted {
            epoch,
            journal_length,
            created: created_ids(&before, self.engine.scene().current()),
        })
    }

    /// Publishes the lightmap's changed tiles and the estimate; true when anything changed.
    fn publish(&mut self) -> bool {
        let dirty = self.engine.take_dirty_tiles();
        let estimate = self.engine.estimate();
        let tile_errors = self.engine.tile_estimates();
        let state = self.engine.scene().current().clone();
        let journal_length = self.journal.as_ref().map_or(0, |j| j.len());
        let mut p = self.shared.published.write().unwrap();
        let next = p.seq + 1;
        let changed = p.refresh_tiles(self.engine.lightmap(), &dirty, next);
        if changed == 0
            && p.estimate == estimate
            && p.epoch == state.epoch.0
            && p.journal_length == journal_length
        {
            return false;
        }
        p.seq = next;
        p.epoch = state.epoch.0;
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
        m.converged.store(estimate.converged as u64, Relaxed);
        self.shared.seq.send_replace(next);
        true
    }
}

/// Ids present after an edit batch and not before.
fn created_ids(before: &SceneState, after: &SceneState) -> Created {
    fn new<K: Ord + Copy, V>(
        b: &std::collections::BTreeMap<K, V>,
        a: &std::collections::BTreeMap<K, V>,
        id: impl Fn(K) -> u32,
    ) -> Vec<u32> {
        a.keys().filter(|k| !b.contains_key(k)).map(|k| id(*k)).collect()
    }
    Created {
        meshes: new(&before.meshes, &after.meshes, |k| k.0),
        materials: new(&before.materials, &after.materials, |k| k.0),
        objects: new(&before.objects, &after.objects, |k| k.0),
        lights: new(&before.lights, &after.lights, |k| k.0),
    }
}
