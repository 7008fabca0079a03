//! Server counters and gauges, rendered as Prometheus text for `GET /metrics`. Everything is
//! an atomic: the engine thread and connection tasks update them without locks.

use std::fmt::Write;
use std::sync::atomic::{AtomicU64, Ordering::Relaxed};
use std::sync::Arc;

/// A latency histogram with fixed bucket bounds (seconds).
pub struct Histogram {
    bounds: &'static [f64],
    buckets: Vec<AtomicU64>,
    count: AtomicU64,
    /// Sum in microseconds.
    sum_us: AtomicU64,
}

const LATENCY_BOUNDS: &[f64] = &[
    0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0,
];

impl Histogram {
    fn new() -> Histogram {
        Histogram {
            bounds: LATENCY_BOUNDS,
            buckets: LATENCY_BOUNDS.iter().map(|_| AtomicU64::new(0)).collect(),
            count: AtomicU64::new(0),
            sum_us: AtomicU64::new(0),
        }
    }

    pub fn observe(&self, seconds: f64) {
        for (b, n) in self.bounds.iter().zip(&self.buckets) {
            if seconds <= *b {
                n.fetch_add(1, Relaxed);
            }
        }
        self.count.fetch_add(1, Relaxed);
        self.sum_us.fetch_add((seconds * 1e6) as u64, Relaxed);
    }

    fn render(&self, out: &mut String, name: &str, help: &str) {
        let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} histogram");
        for (b, n) in self.bounds.iter().zip(&self.buckets) {
            let _ = writeln!(out, "{name}_bucket{{le=\"{b}\"}} {}", n.load(Relaxed));
        }
        let count = self.count.load(Relaxed);
        let _ = writeln!(out, "{name}_bucket{{le=\"+Inf\"}} {count}");
        let _ = writeln!(out, "{name}_sum {}", self.sum_us.load(Relaxed) as f64 / 1e6);
        let _ = writeln!(out, "{name}_count {count}");
    }
}

/// A float gauge stored as bits.
#[derive(Default)]
pub struct Gauge(AtomicU64);

impl Gauge {
    pub fn set(&self, v: f64) {
        self.0.store(v.to_bits(), Relaxed);
    }

    pub fn get(&self) -> f64 {
        f64::from_bits(self.0.load(Relaxed))
    }
}

/// Everything `/metrics` reports.
pub struct Metrics {
    pub steps: AtomicU64,
    pub node_updates: AtomicU64,
    pub edits_accepted: AtomicU64,
    pub edits_rejected: AtomicU64,
    pub messages: AtomicU64,
    pub error_replies: AtomicU64,
    pub rate_limited: AtomicU64,
    pub publications: AtomicU64,
    pub frames_sent: AtomicU64,
    pub frame_bytes_sent: AtomicU64,
    pub connections: AtomicU64,
    /// TCP connections closed unanswered because a cap was reached.
    pub connections_refused: Arc<AtomicU64>,
    /// Probes stopped because their client went.
    pub probes_cancelled: AtomicU64,
    /// Probes refused `busy`.
    pub probes_refused: AtomicU64,
    pub subscribers: AtomicU64,
    pub invalid_flux: Gauge,
    pub relative_invalid_flux: Gauge,
    pub rms_lux: Gauge,
    pub pending_updates: AtomicU64,
    pub command_queue: AtomicU64,
    pub converged: AtomicU64,
    /// Node updates per second over the last second of stepping.
    pub update_rate: Gauge,
    pub step_seconds: Histogram,
    pub edit_apply_seconds: Histogram,
    pub journal_sync_seconds: Histogram,
}

impl Default for Metrics {
    fn default() -> Self {
        Metrics {
            steps: AtomicU64::new(0),
            node_updates: AtomicU64::new(0),
            edits_accepted: AtomicU64::new(0),
            edits_rejected: AtomicU64::new(0),
            messages: AtomicU64::new(0),
            error_replies: AtomicU64::new(0),
            rate_limited: AtomicU64::new(0),
            publications: AtomicU64::new(0),
            frames_sent: AtomicU64::new(0),
            frame_bytes_sent: AtomicU64::new(0),
            connections: AtomicU64::new(0),
            connections_refused: Arc::default(),
            probes_cancelled: AtomicU64::new(0),
            probes_refused: AtomicU64::new(0),
            subscribers: AtomicU64::new(0),
            invalid_flux: Gauge::default(),
            relative_invalid_flux: Gauge::default(),
            rms_lux: Gauge::default(),
            pending_updates: AtomicU64::new(0),
            command_queue: AtomicU64::new(0),
            converged: AtomicU64::new(0),
            update_rate: Gauge::default(),
            step_seconds: Histogram::new(),
            edit_apply_seconds: Histogram::new(),
            journal_sync_seconds: Histogram::new(),
        }
    }
}

impl Metrics {
    /// Prometheus text exposition.
    pub fn render(&self) -> String {
        let mut out = String::new();
        let counters: [(&str, &str, &AtomicU64); 14] = [
            ("kiln_steps_total", "Engine steps run.", &self.steps),
            (
                "kiln_node_updates_total",
                "Whole node updates applied to the lightmap.",
                &self.node_updates,
            ),
            (
                "kiln_edits_accepted_total",
                "Edits journaled and applied.",
                &self.edits_accepted,
            ),
            (
                "kiln_edits_rejected_total",
                "Edits rejected (invalid, unknown id, limits).",
                &self.edits_rejected,
            ),
            (
                "kiln_messages_total",
                "Client messages received.",
                &self.messages,
            ),
            (
                "kiln_error_replies_total",
                "Error replies sent.",
                &self.error_replies,
            ),
            (
                "kiln_rate_limited_total",
                "Messages dropped by the rate limit.",
                &self.rate_limited,
            ),
            (
                "kiln_publications_total",
                "Lightmap states published to subscribers.",
                &self.publications,
            ),
            (
                "kiln_frames_sent_total",
                "Binary tile frames sent.",
                &self.frames_sent,
            ),
            (
                "kiln_frame_bytes_sent_total",
                "Bytes of binary tile frames sent.",
                &self.frame_bytes_sent,
            ),
            (
                "kiln_connections_total",
                "Websocket connections accepted.",
                &self.connections,
            ),
            (
                "kiln_connections_refused_total",
                "TCP connections closed unanswered at the connection caps.",
                &self.connections_refused,
            ),
            (
                "kiln_probes_cancelled_total",
                "Probes stopped because their client went.",
                &self.probes_cancelled,
            ),
            (
                "kiln_probes_refused_total",
                "Probes refused busy (queue full).",
                &self.probes_refused,
            ),
        ];
        for (name, help, v) in counters {
            let _ = writeln!(
                out,
                "# HELP {name} {help}\n# TYPE {name} counter\n{name} {}",
                v.load(Relaxed)
            );
        }
        let gauges: [(&str, &str, f64); 7] = [
            (
                "kiln_subscribers",
                "Current subscriptions.",
                self.subscribers.load(Relaxed) as f64,
            ),
            (
                "kiln_invalid_flux_lumens",
                "Luminous flux known to be wrong in the lightmap.",
                self.invalid_flux.get(),
            ),
            (
                "kiln_invalid_flux_relative",
                "Invalid flux over all flux.",
                self.relative_invalid_flux.get(),
            ),
            (
                "kiln_estimated_rms_lux",
                "Estimated RMS error over lightmapped texels.",
                self.rms_lux.get(),
            ),
            (
                "kiln_pending_updates",
                "Node updates queued in the engine.",
                self.pending_updates.load(Relaxed) as f64,
            ),
            (
                "kiln_command_queue",
                "Commands waiting for the engine thread.",
                self.command_queue.load(Relaxed) as f64,
            ),
            (
                "kiln_converged",
                "1 when the lightmap equals a fresh bake of the scene.",
                self.converged.load(Relaxed) as f64,
            ),
        ];
        for (name, help, v) in gauges {
            let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} gauge\n{name} {v}");
        }
        let _ = writeln!(
            out,
            "# HELP kiln_updates_per_second Node updates per second over the last second.\n# TYPE kiln_updates_per_second gauge\nkiln_updates_per_second {}",
            self.update_rate.get()
        );
        self.step_seconds.render(
            &mut out,
            "kiln_step_seconds",
            "Duration of one engine step.",
        );
        self.edit_apply_seconds.render(
            &mut out,
            "kiln_edit_ack_seconds",
            "From an edit reaching the engine thread to its ack (validate, journal, apply).",
        );
        self.journal_sync_seconds.render(
            &mut out,
            "kiln_journal_sync_seconds",
            "Journal append and fsync.",
        );
        out
    }
}

/// Build and process metrics in Prometheus' standard names: what the package is, and the
/// memory, CPU time, threads and descriptors of this process (Linux's /proc; elsewhere only
/// the build info).
pub fn render_process(out: &mut String, started: std::time::SystemTime) {
    let _ = writeln!(
        out,
        "# HELP kiln_build_info The kiln build serving.\n# TYPE kiln_build_info gauge\nkiln_build_info{{version=\"{}\"}} 1",
        env!("CARGO_PKG_VERSION")
    );
    let start = started
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64());
    let mut gauges = vec![(
        "process_start_time_seconds",
        "Start time of the process since the Unix epoch.",
        start,
    )];
    if let Ok(status) = std::fs::read_to_string("/proc/self/status") {
        let kib = |key: &str| {
            status
                .lines()
                .find(|l| l.starts_with(key))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|v| v.parse::<f64>().ok())
        };
        if let Some(v) = kib("VmRSS:") {
            gauges.push((
                "process_resident_memory_bytes",
                "Resident memory.",
                v * 1024.0,
            ));
        }
        if let Some(v) = kib("VmSize:") {
            gauges.push((
                "process_virtual_memory_bytes",
                "Virtual memory.",
                v * 1024.0,
            ));
        }
        if let Some(v) = kib("Threads:") {
            gauges.push(("process_threads", "Threads of the process.", v));
        }
    }
    if let Ok(fds) = std::fs::read_dir("/proc/self/fd") {
        gauges.push((
            "process_open_fds",
            "Open file descriptors.",
            fds.count() as f64,
        ));
    }
    for (name, help, v) in gauges {
        let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} gauge\n{name} {v}");
    }
    // utime and stime, fields 14 and 15 of /proc/self/stat, in clock ticks (100 a second
    // on every Linux kiln runs on); the name field may hold spaces, so count after its ')'.
    if let Some(ticks) = std::fs::read_to_string("/proc/self/stat")
        .ok()
        .and_then(|s| {
            let rest = s.rsplit_once(')')?.1;
            let f: Vec<&str> = rest.split_whitespace().collect();
            Some(f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?)
        })
    {
        let _ = writeln!(
            out,
            "# HELP process_cpu_seconds_total User and system CPU time.\n# TYPE process_cpu_seconds_total counter\nprocess_cpu_seconds_total {}",
            ticks / 100.0
        );
    }
}
