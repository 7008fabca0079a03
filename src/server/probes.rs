//! Probes off the engine thread: the engine thread only takes what a probe reads (its baked
//! lights packed, or the published views and its epoch) between two steps; the points are
//! evaluated on a blocking worker, at most [`EVALUATING`] probes at once and
//! [`MAX_QUEUED`] waiting in all (more are refused `busy`), and an evaluation stops when the
//! client that asked has gone. So a flood of probes — abandoned or not — never delays an
//! acknowledged edit on the engine thread. Over HTTP each client address may probe at most
//! `max_probe_points` points a second (bursts of twice that: [`PointRates`]).

use super::protocol::{ErrorCode, ProtocolError};
use super::worker::{Command, ProbeAnswer};
use super::App;
use crate::engine::{LightProbe, LightmapProbe, ProbeRefusal};
use glam::Vec3;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering::Relaxed};
use std::sync::Arc;

/// Probes evaluated at once (each on one thread: the engine keeps the other cores).
pub const EVALUATING: usize = 2;
/// Probes waiting or being evaluated, over all clients.
pub const MAX_QUEUED: usize = 16;
/// Points evaluated between two looks at whether the client is still there.
const CHUNK: usize = 256;

/// What one probe reads.
pub enum Job {
    Lights(LightProbe),
    Lightmap(LightmapProbe),
}

/// A probe's inputs with the state they were taken on.
pub struct Snapshot {
    pub seq: u64,
    pub epoch: u64,
    pub job: Job,
}

/// The server's probe queue.
pub struct Probes {
    queued: AtomicUsize,
    slots: tokio::sync::Semaphore,
}

impl Default for Probes {
    fn default() -> Self {
        Probes {
            queued: AtomicUsize::new(0),
            slots: tokio::sync::Semaphore::new(EVALUATING),
        }
    }
}

/// Counts a probe in the queue until dropped; when the asking future is dropped (the client
/// went) before the probe was answered, marks it cancelled (an evaluation under way stops)
/// and counts it — whether it was waiting for the engine, for a slot or evaluating.
struct Ticket<'a> {
    queued: &'a AtomicUsize,
    cancelled: Arc<AtomicBool>,
    metrics: &'a super::metrics::Metrics,
    answered: bool,
}

impl Drop for Ticket<'_> {
    fn drop(&mut self) {
        self.queued.fetch_sub(1, Relaxed);
        self.cancelled.store(true, Relaxed);
        if !self.answered {
            self.metrics.probes_cancelled.fetch_add(1, Relaxed);
        }
    }
}

fn busy() -> ProtocolError {
    ProtocolError::new(
        ErrorCode::Busy,
        format!("{MAX_QUEUED} probes are already queued; try again shortly"),
    )
}

/// Probes `points` (position, normal) from `source`; `busy` when the queue is full.
pub async fn probe(
    app: &App,
    points: Vec<(Vec3, Vec3)>,
    source: super::protocol::ProbeSource,
) -> Result<ProbeAnswer, ProtocolError> {
    let probes = &app.probes;
    if probes.queued.fetch_add(1, Relaxed) >= MAX_QUEUED {
        probes.queued.fetch_sub(1, Relaxed);
        app.shared.metrics.probes_refused.fetch_add(1, Relaxed);
        return Err(busy());
    }
    let mut ticket = Ticket {
        queued: &probes.queued,
        cancelled: Arc::default(),
        metrics: &app.shared.metrics,
        answered: false,
    };
    let answer = async {
        let (reply, rx) = tokio::sync::oneshot::channel();
        app.command(Command::Probe { source, reply });
        let stopped = || ProtocolError::new(ErrorCode::Internal, "the engine has stopped");
        let snapshot = rx.await.map_err(|_| stopped())?;
        let _slot = probes.slots.acquire().await.map_err(|_| stopped())?;
        let cancelled = ticket.cancelled.clone();
        let (seq, epoch) = (snapshot.seq, snapshot.epoch);
        let lux = tokio::task::spawn_blocking(move || evaluate(&snapshot.job, &points, &cancelled))
            .await
            .map_err(|e| ProtocolError::new(ErrorCode::Internal, e.to_string()))?;
        let readings = lux.ok_or_else(|| ProtocolError::new(ErrorCode::Internal, "cancelled"))?;
        let lux = readings.iter().map(|r| r.ok()).collect();
        let reasons = readings.iter().map(|r| r.err()).collect();
        Ok(ProbeAnswer {
            seq,
            epoch,
            lux,
            reasons,
        })
    }
    .await;
    ticket.answered = true;
    answer
}

/// Evaluates the points in chunks, stopping (None) once `cancelled` is set.
fn evaluate(
    job: &Job,
    points: &[(Vec3, Vec3)],
    cancelled: &AtomicBool,
) -> Option<Vec<Result<[f32; 3], ProbeRefusal>>> {
    let mut out = Vec::with_capacity(points.len());
    for chunk in points.chunks(CHUNK) {
        if cancelled.load(Relaxed) {
            return None;
        }
        out.extend(chunk.iter().map(|&(p, n)| match job {
            Job::Lights(l) => l.read(p, n).map(|v| v.to_array()),
            Job::Lightmap(m) => m.read(p, n).map(|v| v.to_array()),
        }));
    }
    Some(out)
}

/// Probe points per second per client address: token buckets, `rate` a second, bursts of
/// twice that.
#[derive(Default)]
pub struct PointRates {
    buckets:
        std::sync::Mutex<std::collections::HashMap<std::net::IpAddr, (f64, std::time::Instant)>>,
}

impl PointRates {
    /// Takes `points` from `address`'s bucket; false (and nothing taken) when it holds fewer.
    pub fn take(&self, address: std::net::IpAddr, points: usize, rate: usize) -> bool {
        let now = std::time::Instant::now();
        let full = 2.0 * rate as f64;
        let mut buckets = self.buckets.lock().unwrap();
        if buckets.len() > 4096 {
            // Forget addresses whose buckets have refilled: they would start full anyway.
            buckets.retain(|_, (tokens, at)| {
                let refilled = *tokens + now.duration_since(*at).as_secs_f64() * rate as f64;
                refilled < full
            });
        }
        let (tokens, at) = buckets.entry(address).or_insert((full, now));
        *tokens = (*tokens + now.duration_since(*at).as_secs_f64() * rate as f64).min(full);
        *at = now;
        if *tokens >= points as f64 {
            *tokens -= points as f64;
            true
        } else {
            false
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn point_rates_refuse_a_burst_past_twice_the_rate_per_address() {
        let rates = PointRates::default();
        let (a, b) = ([10, 0, 0, 1].into(), [10, 0, 0, 2].into());
        assert!(rates.take(a, 1500, 1000));
        assert!(!rates.take(a, 600, 1000), "over the burst");
        assert!(rates.take(a, 400, 1000));
        assert!(
            rates.take(b, 2000, 1000),
            "another address has its own bucket"
        );
    }
}
