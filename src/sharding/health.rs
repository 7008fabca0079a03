//! A worker's `/healthz` and `/metrics` (`kiln worker --listen ADDR`), as `kiln serve` has
//! them: what it holds and has done, read from [`WorkerState`] that its loop updates.

use axum::extract::State;
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering::Relaxed};
use std::sync::{Arc, Mutex};

/// What a worker reports; its loop writes, the endpoints read.
#[derive(Debug, Default)]
pub struct WorkerState {
    /// Its shard (index, count) once it holds one.
    pub shard: Mutex<Option<(u32, u32)>>,
    pub epoch: AtomicU64,
    pub records: AtomicU64,
    pub converged: AtomicBool,
    pub steps: AtomicU64,
    pub evaluations: AtomicU64,
    pub tiles_published: AtomicU64,
    pub bytes_published: AtomicU64,
    /// The journal record of the snapshot its shard was taken over from, if it was.
    pub resumed_from: Mutex<Option<u64>>,
    pub snapshots_written: AtomicU64,
    /// The last snapshot written: its journal record and size in bytes.
    pub snapshot_record: AtomicU64,
    pub snapshot_bytes: AtomicU64,
    /// Why it stopped working (a lost lease, a failed step), if it did.
    pub failure: Mutex<Option<String>>,
}

/// `/healthz`: 200 with what it holds while it works (a worker waiting for a shard is
/// healthy: it stands by), 503 with the reason once it failed.
async fn healthz(State(s): State<Arc<WorkerState>>) -> Response {
    let failure = s.failure.lock().unwrap().clone();
    let shard = *s.shard.lock().unwrap();
    let body = serde_json::json!({
        "status": if failure.is_some() { "failing" } else { "ok" },
        "shard": shard.map(|(i, n)| [i, n]),
        "epoch": s.epoch.load(Relaxed),
        "records": s.records.load(Relaxed),
        "converged": s.converged.load(Relaxed),
        "resumed_from_record": *s.resumed_from.lock().unwrap(),
        "snapshot_record": (s.snapshots_written.load(Relaxed) > 0)
            .then(|| s.snapshot_record.load(Relaxed)),
        "reasons": failure.into_iter().collect::<Vec<_>>(),
    });
    let code = if body["status"] == "ok" {
        StatusCode::OK
    } else {
        StatusCode::SERVICE_UNAVAILABLE
    };
    (
        code,
        [(header::CONTENT_TYPE, "application/json")],
        body.to_string(),
    )
        .into_response()
}

/// `/metrics`: Prometheus text.
async fn metrics(State(s): State<Arc<WorkerState>>) -> Response {
    let shard = *s.shard.lock().unwrap();
    let mut out = String::new();
    let mut metric = |name: &str, kind: &str, help: &str, value: u64| {
        out.push_str(&format!(
            "# HELP {name} {help}\n# TYPE {name} {kind}\n{name} {value}\n"
        ));
    };
    metric(
        "kiln_worker_shard_index",
        "gauge",
        "The shard this worker bakes (0, with a count of 0, before it holds one).",
        shard.map_or(0, |s| s.0 as u64),
    );
    metric(
        "kiln_worker_shard_count",
        "gauge",
        "How many shards the bake is cut into (0 before a shard is held).",
        shard.map_or(0, |s| s.1 as u64),
    );
    metric(
        "kiln_worker_epoch",
        "gauge",
        "The scene epoch applied.",
        s.epoch.load(Relaxed),
    );
    metric(
        "kiln_worker_journal_records",
        "gauge",
        "Journal records applied.",
        s.records.load(Relaxed),
    );
    metric(
        "kiln_worker_converged",
        "gauge",
        "1 when its tiles equal a fresh bake of its epoch.",
        s.converged.load(Relaxed) as u64,
    );
    metric(
        "kiln_worker_steps_total",
        "counter",
        "Engine steps taken.",
        s.steps.load(Relaxed),
    );
    metric(
        "kiln_worker_evaluations_total",
        "counter",
        "Texel-light pairs evaluated.",
        s.evaluations.load(Relaxed),
    );
    metric(
        "kiln_worker_tiles_published_total",
        "counter",
        "Tile-sums messages published.",
        s.tiles_published.load(Relaxed),
    );
    metric(
        "kiln_worker_bytes_published_total",
        "counter",
        "Bytes of tile-sums messages published.",
        s.bytes_published.load(Relaxed),
    );
    metric(
        "kiln_worker_resumed_record",
        "gauge",
        "The journal record of the snapshot its shard was resumed from (0: baked from the start).",
        s.resumed_from.lock().unwrap().unwrap_or(0),
    );
    metric(
        "kiln_worker_snapshots_total",
        "counter",
        "Snapshots of its shard written.",
        s.snapshots_written.load(Relaxed),
    );
    metric(
        "kiln_worker_snapshot_record",
        "gauge",
        "The journal record of the last snapshot written.",
        s.snapshot_record.load(Relaxed),
    );
    metric(
        "kiln_worker_snapshot_bytes",
        "gauge",
        "The size of the last snapshot written.",
        s.snapshot_bytes.load(Relaxed),
    );
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], out).into_response()
}

/// Serves the endpoints on `listener` until the process ends.
pub async fn serve(listener: tokio::net::TcpListener, state: Arc<WorkerState>) {
    let app = Router::new()
        .route("/healthz", get(healthz))
        .route("/metrics", get(metrics))
        .with_state(state);
    if let Err(e) = axum::serve(listener, app).await {
        tracing::error!("worker endpoints: {e}");
    }
}
