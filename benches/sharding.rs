//! Sharding on NATS (issue 20): what a bake cut into N shards costs, on a real
//! `nats-server -js` with the real `kiln serve --nats --shards N` front and N `kiln worker`
//! processes, for N = 1, 2, 3.
//!
//! This machine has 2 cores, so it measures work, not speed-up. Every kiln process runs one
//! accumulation thread (`RAYON_NUM_THREADS=1`, the CPU share fixed) and its work is its CPU
//! time (`utime + stime` from `/proc/PID/stat`): what its wall time would be alone on a
//! machine of one such core. Measured per run, per phase (the bake, then each edit, each to
//! the front's convergence):
//!
//! - texel-light evaluations per worker and how even they are (max / mean);
//! - messages and bytes on the bus (`kiln.KEY.>`: the journal's records, tile sums, statuses);
//! - edit → first tile of the edit's epoch on the bus (`Kiln-Epoch` header), and → the
//!   front's first delta, against edit → first delta of a single-process `kiln serve` with
//!   the same settings;
//! - each worker's CPU seconds;
//! - (N = 3) snapshot size, and the time for a fresh worker to take a shard over from its
//!   snapshot against baking it from the log's start.
//!
//! The model of wall time on N machines: T(N) = R + S · max_i(e_i) / Σe, where R is the
//! replicated part (an engine restricted to `Shard::NOTHING`: atlas, paths, clusters,
//! schedule, no texel) and S the sharded part (one whole engine's CPU time less R), both
//! measured in this process on the same log's settings, and e_i shard i's evaluations. It is
//! checked against the slowest worker's CPU time in each run.
//!
//! Prints tables, writes `target/bench/sharding.csv` and `target/bench/sharding.svg` (copied
//! to `docs/plots/` under `--bench`). Run: `cargo bench --bench sharding [-- TEXELS/M]` (24
//! by default); under
//! `cargo test` a small smoke run of N = 1 and 2 (skipped, saying so, without nats-server).

#[path = "../tests/server_support/mod.rs"]
mod server_support;

use futures_util::{SinkExt, StreamExt};
use kiln::accumulate::Backend;
use kiln::atlas::shard::Shard;
use kiln::engine::{Engine, StepBudget};
use serde_json::{json, Value};
use server_support::nats::{nats_server, sharded_edits, spawn_listening_worker, start_nats, Nats};
use server_support::{http_get, spawn_serve};
use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::process::{Child, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio_tungstenite::tungstenite::Message;

const TOKEN: &str = "sharding-bench-token-0123456789";

/// What the bench bakes: `kiln serve` flags.
struct Setup {
    density: String,
    paths: &'static str,
    budget: &'static str,
    counts: Vec<u32>,
}

fn serve_flags(s: &Setup) -> Vec<&str> {
    vec![
        "--demo",
        "cornell",
        "--device",
        "cpu",
        "--paths",
        s.paths,
        "--budget",
        s.budget,
        "--texel-density",
        &s.density,
    ]
}

/// The bake, then each of [`sharded_edits`] (a move, a power change, an added object with a
/// page of its own): the phases measured.
fn phase_names() -> Vec<String> {
    let mut names = vec!["bake".to_string()];
    names.extend(
        sharded_edits()
            .iter()
            .map(|e| e["edit"].as_str().unwrap().to_string()),
    );
    names
}

/// CPU seconds process `pid` has used (Linux's USER_HZ is 100).
fn cpu_seconds(pid: u32) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
    let Some((_, rest)) = stat.rsplit_once(')') else {
        return 0.0;
    };
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    (ticks(11) + ticks(12)) / 100.0
}

/// A message seen on the bus.
struct BusMessage {
    at: Instant,
    subject: String,
    bytes: usize,
    epoch: Option<u64>,
    status: Option<kiln::sharding::bus::Status>,
    /// A tile-sums message's tile (page, x, y).
    tile: Option<(u32, u32, u32)>,
}

type Bus = Arc<Mutex<Vec<BusMessage>>>;

/// Records every message on `kiln.KEY.>`.
async fn record_bus(url: &str, key: &str) -> Bus {
    let client = async_nats::connect(url).await.unwrap();
    let mut sub = client.subscribe(format!("kiln.{key}.>")).await.unwrap();
    let bus: Bus = Arc::default();
    let out = bus.clone();
    tokio::spawn(async move {
        let _client = client;
        while let Some(m) = sub.next().await {
            let header = |name: &str| {
                m.headers
                    .as_ref()
                    .and_then(|h| h.get(name))
                    .and_then(|v| v.as_str().parse().ok())
            };
            let status = m
                .subject
                .ends_with(".status")
                .then(|| serde_json::from_slice(&m.payload).ok())
                .flatten();
            let tile = m
                .subject
                .contains(".tiles.")
                .then(|| kiln::sharding::bus::TileSums::decode(&m.payload).ok())
                .flatten()
                .map(|t| (t.tile.page, t.tile.x, t.tile.y));
            out.lock().unwrap().push(BusMessage {
                tile,
                at: Instant::now(),
                subject: m.subject.to_string(),
                bytes: m.payload.len(),
                epoch: header("Kiln-Epoch"),
                status,
            });
        }
    });
    bus
}

/// (arrival, epoch) of every update carrying frames, seen by a viewer of the server at `addr`.
type Deltas = Arc<Mutex<Vec<(Instant, u64)>>>;

async fn watch_deltas(addr: std::net::SocketAddr) -> Deltas {
    let (mut ws, _) = tokio_tungstenite::connect_async(format!("ws://{addr}/ws"))
        .await
        .unwrap();
    for m in [
        json!({"type": "hello", "id": 0, "protocol": [1], "role": "viewer"}),
        json!({"type": "subscribe", "id": 1, "encoding": "f16"}),
    ] {
        ws.send(Message::Text(m.to_string().into())).await.unwrap();
    }
    let deltas: Deltas = Arc::default();
    let out = deltas.clone();
    tokio::spawn(async move {
        while let Some(Ok(m)) = ws.next().await {
            if let Message::Text(t) = m {
                let v: Value = serde_json::from_str(t.as_str()).unwrap_or_default();
                if v["type"] == "update" && v["frames"].as_u64() > Some(0) {
                    let epoch = v["epoch"].as_u64().unwrap_or(0);
                    out.lock().unwrap().push((Instant::now(), epoch));
                }
            }
        }
    });
    deltas
}

/// An editor on the server at `addr`.
struct Editor {
    ws: tokio_tungstenite::WebSocketStream<
        tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>,
    >,
    id: u64,
}

impl Editor {
    async fn connect(addr: std::net::SocketAddr) -> Editor {
        let (mut ws, _) = tokio_tungstenite::connect_async(format!("ws://{addr}/ws"))
            .await
            .unwrap();
        let hello = json!({"type": "hello", "id": 0, "protocol": [1], "role": "editor",
                           "token": TOKEN});
        ws.send(Message::Text(hello.to_string().into()))
            .await
            .unwrap();
        let mut e = Editor { ws, id: 0 };
        assert_eq!(e.reply(0).await["type"], "welcome");
        e
    }

    async fn reply(&mut self, id: u64) -> Value {
        loop {
            let m = tokio::time::timeout(server_support::DEADLINE, self.ws.next())
                .await
                .expect("a reply")
                .unwrap()
                .unwrap();
            if let Message::Text(t) = m {
                let v: Value = serde_json::from_str(t.as_str()).unwrap();
                if v["id"] == id {
                    return v;
                }
            }
        }
    }

    /// Sends `edit`; when it was sent and the epoch its ack names.
    async fn edit(&mut self, edit: &Value) -> (Instant, u64) {
        self.id += 1;
        let m = json!({"type": "edit", "id": self.id, "edit": edit});
        let at = Instant::now();
        self.ws
            .send(Message::Text(m.to_string().into()))
            .await
            .unwrap();
        let ack = self.reply(self.id).await;
        assert_eq!(ack["type"], "ack", "{ack}");
        (at, ack["epoch"].as_u64().unwrap())
    }
}

/// Waits until the server at `addr` is converged at `epoch`.
async fn converged_at(addr: std::net::SocketAddr, epoch: u64) {
    let start = Instant::now();
    loop {
        let (_, _, body) = http_get(addr, "/healthz").await;
        let h: Value = serde_json::from_slice(&body).unwrap_or_default();
        if h["converged"] == true && h["epoch"] == epoch {
            return;
        }
        assert!(
            start.elapsed() < Duration::from_secs(1200),
            "not converged at {epoch}: {h}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

fn spawn_front(url: &str, key: &str, shards: Option<u32>, setup: &Setup, dir: &Path) -> Child {
    let token = dir.join("token");
    std::fs::write(&token, format!("{TOKEN}\n")).unwrap();
    let count = shards.map(|n| n.to_string()).unwrap_or_default();
    let mut flags = serve_flags(setup);
    if shards.is_some() {
        flags.extend(["--nats", url, "--nats-log", key, "--shards", &count]);
    }
    let mut args: Vec<&OsStr> = flags.iter().map(OsStr::new).collect();
    args.extend([OsStr::new("--token-file"), token.as_os_str()]);
    let log = std::fs::File::create(dir.join(format!("front-{key}.log"))).unwrap();
    let (child, addr) = spawn_serve(&args, Stdio::from(log));
    FRONT.lock().unwrap().replace(addr);
    child
}

/// The address of the front last started.
static FRONT: Mutex<Option<std::net::SocketAddr>> = Mutex::new(None);

/// One phase of a sharded run.
#[derive(Clone, Debug, Default)]
struct Phase {
    /// Per worker: CPU seconds and evaluations in this phase.
    cpu: Vec<f64>,
    evaluations: Vec<u64>,
    /// Bus messages and bytes: all, and of tile sums.
    messages: usize,
    bytes: usize,
    tile_messages: usize,
    tile_bytes: usize,
    /// Distinct tiles among them.
    tiles: usize,
    /// Edit → first tile of its epoch on the bus, → the front's first delta (ms).
    bus_first_ms: Option<f64>,
    front_first_ms: Option<f64>,
    /// Edit → the front converged (ms).
    converged_ms: f64,
}

/// What a run of N workers measured.
struct Run {
    workers: u32,
    phases: Vec<Phase>,
    snapshot_bytes: Vec<u64>,
    /// The sums they hold, before deflate (bytes).
    snapshot_raw: u64,
    /// (N = 3) a fresh worker taking shard 1 over: from its snapshot, and from the log's
    /// start (seconds to converged, CPU seconds).
    resume: Option<[(f64, f64); 2]>,
}

/// Waits until this bench has seen every worker's converged status on `records` records:
/// the front may converge on them before this bench's own subscription has read the tiles
/// sent before them, which would count in the next phase.
async fn settled(bus: &Bus, pids: &[u32], records: u64) {
    let start = Instant::now();
    loop {
        let all = {
            let b = bus.lock().unwrap();
            pids.iter().all(|pid| {
                b.iter().any(|m| {
                    m.status
                        .as_ref()
                        .is_some_and(|s| s.worker == *pid && s.converged && s.records == records)
                })
            })
        };
        if all {
            return;
        }
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "statuses missing"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
}

/// Latest evaluations each worker process reported.
fn evaluations_by_worker(bus: &Bus, pids: &[u32]) -> Vec<u64> {
    let bus = bus.lock().unwrap();
    pids.iter()
        .map(|pid| {
            bus.iter()
                .rev()
                .find_map(|m| {
                    m.status
                        .as_ref()
                        .filter(|s| s.worker == *pid)
                        .map(|s| s.evaluations)
                })
                .unwrap_or(0)
        })
        .collect()
}

async fn sharded_run(nats: &Nats, n: u32, setup: &Setup, dir: &Path) -> Run {
    let key = format!("bench{n}");
    let bus = record_bus(&nats.url, &key).await;
    let mut front = spawn_front(&nats.url, &key, Some(n), setup, dir);
    let addr = FRONT.lock().unwrap().unwrap();
    let deltas = watch_deltas(addr).await;
    let start = Instant::now();
    let mut workers: Vec<(Child, std::net::SocketAddr)> = (0..n)
        .map(|i| {
            let shard = format!("{i}/{n}");
            let log = dir.join(format!("worker-{key}-{i}.log"));
            spawn_listening_worker(
                &nats.url,
                &key,
                &["--shard", &shard, "--snapshot-seconds", "0.2"],
                &log,
            )
        })
        .collect();
    let pids: Vec<u32> = workers.iter().map(|(w, _)| w.id()).collect();
    let mut phases = Vec::new();
    let mut cpu_before = vec![0.0; n as usize];
    let mut evaluations_before = vec![0u64; n as usize];
    let mut bus_before = 0;
    let mut done = |phase_start: Instant, epoch: u64, bus_before: &mut usize| {
        let cpu: Vec<f64> = pids.iter().map(|&p| cpu_seconds(p)).collect();
        let evaluations = evaluations_by_worker(&bus, &pids);
        let b = bus.lock().unwrap();
        let seen = &b[*bus_before..];
        let tiles = || seen.iter().filter(|m| m.subject.contains(".tiles."));
        let bus_first = seen
            .iter()
            .find(|m| m.epoch.is_some_and(|e| e >= epoch))
            .map(|m| m.at);
        // Workers publish nothing while converged, so every tile after the edit is of its
        // epoch (the bus's `Kiln-Epoch` says so), and so is the front's first delta.
        let front_first = deltas
            .lock()
            .unwrap()
            .iter()
            .find(|(at, e)| *at >= phase_start && *e >= epoch)
            .map(|(at, _)| *at);
        let ms = |t: Instant| (t - phase_start).as_secs_f64() * 1e3;
        let phase = Phase {
            cpu: cpu.iter().zip(&cpu_before).map(|(a, b)| a - b).collect(),
            evaluations: evaluations
                .iter()
                .zip(&evaluations_before)
                .map(|(a, b)| a - b)
                .collect(),
            messages: seen.len(),
            bytes: seen.iter().map(|m| m.bytes).sum(),
            tile_messages: tiles().count(),
            tile_bytes: tiles().map(|m| m.bytes).sum(),
            tiles: tiles()
                .filter_map(|m| m.tile)
                .collect::<std::collections::BTreeSet<_>>()
                .len(),
            bus_first_ms: bus_first.map(ms),
            front_first_ms: front_first.map(ms),
            converged_ms: ms(Instant::now()),
        };
        *bus_before = b.len();
        cpu_before = cpu;
        evaluations_before = evaluations;
        phase
    };
    converged_at(addr, 0).await;
    settled(&bus, &pids, 0).await;
    phases.push(done(start, 0, &mut bus_before));
    let mut editor = Editor::connect(addr).await;
    for (r, edit) in sharded_edits().iter().enumerate() {
        let (at, epoch) = editor.edit(edit).await;
        converged_at(addr, epoch).await;
        settled(&bus, &pids, r as u64 + 1).await;
        phases.push(done(at, epoch, &mut bus_before));
    }
    let records = sharded_edits().len() as u64;
    // Each worker's last snapshot holds every record.
    let mut snapshot_bytes = Vec::new();
    for (_, port) in &workers {
        let start = Instant::now();
        loop {
            let (_, _, body) = http_get(*port, "/metrics").await;
            let text = String::from_utf8(body).unwrap();
            let value = |name: &str| {
                text.lines()
                    .find_map(|l| l.strip_prefix(&format!("{name} ")))
                    .and_then(|v| v.parse::<u64>().ok())
                    .unwrap_or(0)
            };
            if value("kiln_worker_snapshot_record") == records {
                snapshot_bytes.push(value("kiln_worker_snapshot_bytes"));
                break;
            }
            assert!(start.elapsed() < Duration::from_secs(60), "no snapshot");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }
    // What the snapshots hold before deflate: 24 bytes a texel.
    let js = async_nats::jetstream::new(async_nats::connect(&nats.url).await.unwrap());
    let store = kiln::sharding::snapshot::store(&js, &key).await.unwrap();
    let mut snapshot_raw = 0u64;
    for i in 0..n {
        let shot = kiln::sharding::snapshot::get(&store, Shard::new(i, n).unwrap())
            .await
            .unwrap()
            .unwrap();
        snapshot_raw += shot
            .tiles
            .iter()
            .map(|t| 24 * t.sums.len() as u64)
            .sum::<u64>();
    }
    let resume = if n == 3 {
        Some(take_over(nats, &key, &bus, &mut workers, dir).await)
    } else {
        None
    };
    for (mut w, _) in workers {
        let _ = w.kill();
        let _ = w.wait();
    }
    front.kill().unwrap();
    front.wait().unwrap();
    Run {
        workers: n,
        phases,
        snapshot_bytes,
        snapshot_raw,
        resume,
    }
}

/// Kills the worker of shard 1 and starts a fresh one: once with its snapshot in the store,
/// once with it removed. Seconds to its converged status on every record, and its CPU
/// seconds, for each.
async fn take_over(
    nats: &Nats,
    key: &str,
    bus: &Bus,
    workers: &mut [(Child, std::net::SocketAddr)],
    dir: &Path,
) -> [(f64, f64); 2] {
    let records = sharded_edits().len() as u64;
    let mut out = [(0.0, 0.0); 2];
    for (k, from_snapshot) in [true, false].into_iter().enumerate() {
        let (w, _) = &mut workers[1];
        w.kill().unwrap();
        w.wait().unwrap();
        if !from_snapshot {
            let js = async_nats::jetstream::new(async_nats::connect(&nats.url).await.unwrap());
            let store = kiln::sharding::snapshot::store(&js, key).await.unwrap();
            store
                .delete(kiln::sharding::snapshot::object_name(
                    Shard::new(1, 3).unwrap(),
                ))
                .await
                .unwrap();
        }
        let start = Instant::now();
        let log = dir.join(format!("worker-{key}-1-again-{k}.log"));
        workers[1] = spawn_listening_worker(
            &nats.url,
            key,
            &["--shard", "1/3", "--snapshot-seconds", "0"],
            &log,
        );
        let pid = workers[1].0.id();
        loop {
            let resumed = bus.lock().unwrap().iter().find_map(|m| {
                m.status
                    .as_ref()
                    .filter(|s| s.worker == pid && s.converged && s.records == records)
                    .map(|s| s.resumed_from)
            });
            if let Some(resumed) = resumed {
                assert_eq!(resumed, from_snapshot.then_some(records));
                break;
            }
            assert!(start.elapsed() < Duration::from_secs(600), "no take-over");
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        out[k] = (start.elapsed().as_secs_f64(), cpu_seconds(pid));
    }
    out
}

/// Edit → first delta (ms) of a single-process `kiln serve` with the same settings, per edit.
async fn single_process(setup: &Setup, dir: &Path) -> Vec<f64> {
    let mut server = spawn_front("", "single", None, setup, dir);
    let addr = FRONT.lock().unwrap().unwrap();
    let deltas = watch_deltas(addr).await;
    converged_at(addr, 0).await;
    let mut editor = Editor::connect(addr).await;
    let mut out = Vec::new();
    for edit in sharded_edits() {
        let (at, epoch) = editor.edit(&edit).await;
        converged_at(addr, epoch).await;
        let first = deltas
            .lock()
            .unwrap()
            .iter()
            .find(|(t, e)| *t >= at && *e >= epoch)
            .map(|(t, _)| (*t - at).as_secs_f64() * 1e3);
        out.push(first.unwrap_or(f64::NAN));
    }
    server.kill().unwrap();
    server.wait().unwrap();
    out
}

/// CPU seconds of this process for each phase of one engine restricted to `shard` (None: a
/// whole engine) on the log's scene and settings, and its evaluations.
fn in_process(settings: &kiln::settings::BakeSettings, shard: Option<Shard>) -> (Vec<f64>, u64) {
    let me = std::process::id();
    let mut marks = vec![cpu_seconds(me)];
    let mut engine = Engine::new(kiln::scene::demo::cornell(), settings.clone(), Backend::Cpu)
        .expect("an engine");
    if let Some(s) = shard {
        engine.restrict_to(s).unwrap();
    }
    let converge = |e: &mut Engine| {
        e.run_to_convergence(StepBudget::default(), 1_000_000)
            .unwrap()
    };
    converge(&mut engine);
    marks.push(cpu_seconds(me));
    for edit in sharded_edits() {
        engine
            .apply(&serde_json::from_value(edit).unwrap())
            .unwrap();
        converge(&mut engine);
        marks.push(cpu_seconds(me));
    }
    let evaluations = engine.evaluations_by_object().iter().sum();
    if shard.is_none() {
        let size = kiln::lightmap::TILE_SIZE;
        let pages: Vec<String> = engine
            .atlas()
            .pages
            .iter()
            .map(|p| {
                format!(
                    "{}×{} ({} tiles)",
                    p.width,
                    p.height,
                    p.width.div_ceil(size) * p.height.div_ceil(size)
                )
            })
            .collect();
        println!("atlas after the edits: {}", pages.join(", "));
    }
    (marks.windows(2).map(|w| w[1] - w[0]).collect(), evaluations)
}

fn main() {
    let benchmarking = std::env::args().any(|a| a == "--bench");
    // `-- DENSITY`: texels per metre (24 by default; 8 in the smoke run).
    let density = std::env::args()
        .skip(1)
        .find(|a| a.parse::<f32>().is_ok_and(|d| d > 0.0));
    let Some(bin) = nats_server() else {
        assert!(
            std::env::var("CI").is_err(),
            "CI must have nats-server (scripts/test.sh installs it)"
        );
        eprintln!("skipped: no nats-server (apt-get install nats-server)");
        return;
    };
    // One accumulation thread in every kiln process, this one included: set before any
    // thread starts (the child processes inherit it).
    std::env::set_var("RAYON_NUM_THREADS", "1");
    let setup = if benchmarking {
        Setup {
            density: density.unwrap_or_else(|| "24".into()),
            paths: "20000",
            budget: "256",
            counts: vec![1, 2, 3],
        }
    } else {
        Setup {
            density: density.unwrap_or_else(|| "8".into()),
            paths: "2000",
            budget: "48",
            counts: vec![1, 2],
        }
    };
    let dir: PathBuf = std::env::temp_dir().join(format!("kiln-sharding-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let (runs, single, settings) = runtime.block_on(async {
        let nats = start_nats(&bin, &dir.join("nats")).await;
        let mut runs = Vec::new();
        for &n in &setup.counts {
            runs.push(sharded_run(&nats, n, &setup, &dir).await);
        }
        let (origin, _, _) = kiln::journal::nats::read(&nats.url, "bench1")
            .await
            .unwrap()
            .unwrap();
        let settings = kiln::settings::BakeSettings::from_origin_text(&origin.settings).unwrap();
        let single = single_process(&setup, &dir).await;
        (runs, single, settings)
    });
    // The model's parts, measured here with the runtime idle.
    let (whole, all_evaluations) = in_process(&settings, None);
    let (replicated, none) = in_process(&settings, Some(Shard::NOTHING));
    assert_eq!(none, 0, "the replicated part evaluates no texel");
    report(
        &setup,
        &runs,
        &single,
        &whole,
        &replicated,
        all_evaluations,
        benchmarking,
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// The model's T(N) for a phase: R + S · (max share of the evaluations).
fn model(whole: f64, replicated: f64, evaluations: &[u64]) -> f64 {
    let total: u64 = evaluations.iter().sum();
    let share = if total == 0 {
        1.0 / evaluations.len() as f64
    } else {
        *evaluations.iter().max().unwrap() as f64 / total as f64
    };
    replicated + (whole - replicated).max(0.0) * share
}

fn report(
    setup: &Setup,
    runs: &[Run],
    single: &[f64],
    whole: &[f64],
    replicated: &[f64],
    all_evaluations: u64,
    benchmarking: bool,
) {
    let names = phase_names();
    println!(
        "\nsharded bake: cornell at {} texels/m, {} paths, budget {}, one thread a process",
        setup.density, setup.paths, setup.budget
    );
    println!("\nmodel parts (this process, CPU s): phase, whole engine, replicated R, sharded S");
    for (p, name) in names.iter().enumerate() {
        println!(
            "  {name:<14} {:>8.2} {:>8.2} {:>8.2}",
            whole[p],
            replicated[p],
            whole[p] - replicated[p]
        );
    }
    println!("  one engine's evaluations: {all_evaluations}");
    let mut csv = String::from(
        "workers,phase,worker_cpu_s,max_worker_cpu_s,model_s,ideal_model_s,evaluations,\
         evenness,bus_messages,bus_bytes,tile_messages,distinct_tiles,tile_bytes,bus_first_ms,\
         front_first_ms,single_first_ms,converged_ms\n",
    );
    println!(
        "\n{:>2} {:<14} {:>22} {:>7} {:>7} {:>7} {:>28} {:>6} {:>6} {:>11} {:>10} {:>8} {:>8} {:>8}",
        "N",
        "phase",
        "worker CPU s",
        "max",
        "model",
        "ideal",
        "evaluations",
        "even",
        "msgs",
        "tiles/dist.",
        "bytes",
        "bus ms",
        "front ms",
        "1-proc"
    );
    for run in runs {
        for (p, ph) in run.phases.iter().enumerate() {
            let max_cpu = ph.cpu.iter().cloned().fold(0.0, f64::max);
            let predicted = model(whole[p], replicated[p], &ph.evaluations);
            let ideal = replicated[p] + (whole[p] - replicated[p]).max(0.0) / run.workers as f64;
            let mean = ph.evaluations.iter().sum::<u64>() as f64 / ph.evaluations.len() as f64;
            let evenness = if mean > 0.0 {
                *ph.evaluations.iter().max().unwrap() as f64 / mean
            } else {
                1.0
            };
            let single_ms = if p == 0 { f64::NAN } else { single[p - 1] };
            let cpus: Vec<String> = ph.cpu.iter().map(|c| format!("{c:.2}")).collect();
            let evals: Vec<String> = ph.evaluations.iter().map(|e| e.to_string()).collect();
            let ms = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.0}"));
            println!(
                "{:>2} {:<14} {:>22} {:>7.2} {:>7.2} {:>7.2} {:>28} {:>6.2} {:>6} {:>11} {:>10} {:>8} {:>8} {:>8}",
                run.workers,
                names[p],
                cpus.join(" "),
                max_cpu,
                predicted,
                ideal,
                evals.join(" "),
                evenness,
                ph.messages,
                format!("{}/{}", ph.tile_messages, ph.tiles),
                ph.bytes,
                ms(ph.bus_first_ms),
                ms(ph.front_first_ms),
                if p == 0 { "-".into() } else { format!("{single_ms:.0}") },
            );
            csv.push_str(&format!(
                "{},{},{},{max_cpu:.3},{predicted:.3},{ideal:.3},{},{evenness:.3},{},{},{},{},{},{},{},{single_ms:.1},{:.1}\n",
                run.workers,
                names[p],
                cpus.join(" "),
                evals.join(" "),
                ph.messages,
                ph.bytes,
                ph.tile_messages,
                ph.tiles,
                ph.tile_bytes,
                ph.bus_first_ms.map_or(String::new(), |v| format!("{v:.1}")),
                ph.front_first_ms.map_or(String::new(), |v| format!("{v:.1}")),
                ph.converged_ms,
            ));
        }
        let kept: u64 = run.snapshot_bytes.iter().sum();
        println!(
            "   snapshots (bytes per worker): {:?}, {kept} in all, of {} bytes of sums ({:.1}%)",
            run.snapshot_bytes,
            run.snapshot_raw,
            100.0 * kept as f64 / run.snapshot_raw as f64
        );
        if let Some([from_snapshot, from_start]) = run.resume {
            println!(
                "   a fresh worker takes shard 1/3 over: from its snapshot {:.2} s ({:.2} CPU s), \
                 from the log's start {:.2} s ({:.2} CPU s)",
                from_snapshot.0, from_snapshot.1, from_start.0, from_start.1
            );
        }
    }
    // Totals over the phases: measured slowest worker against the model, per N.
    println!("\ntotal (bake and edits), CPU s: N, slowest worker, model");
    let mut totals = Vec::new();
    for run in runs {
        let measured: f64 = run
            .phases
            .iter()
            .map(|ph| ph.cpu.iter().cloned().fold(0.0, f64::max))
            .sum();
        let predicted: f64 = run
            .phases
            .iter()
            .enumerate()
            .map(|(p, ph)| model(whole[p], replicated[p], &ph.evaluations))
            .sum();
        println!("  {} {measured:>8.2} {predicted:>8.2}", run.workers);
        totals.push((run.workers, measured, predicted));
    }
    let out = Path::new("target/bench");
    std::fs::create_dir_all(out).unwrap();
    std::fs::write(out.join("sharding.csv"), csv).unwrap();
    let whole_total: f64 = whole.iter().sum();
    let replicated_total: f64 = replicated.iter().sum();
    plot(
        &out.join("sharding.svg"),
        whole_total,
        replicated_total,
        &totals,
    );
    if benchmarking {
        std::fs::create_dir_all("docs/plots").unwrap();
        std::fs::copy(out.join("sharding.svg"), "docs/plots/sharding.svg").unwrap();
    }
}

/// The ideal model T(N) = R + S/N for N = 1..8 against the measured slowest worker of each
/// run, with the model that takes the measured evaluation split.
fn plot(path: &Path, whole: f64, replicated: f64, totals: &[(u32, f64, f64)]) {
    use plotters::prelude::*;
    let root = SVGBackend::new(path, (720, 420)).into_drawing_area();
    root.fill(&WHITE).unwrap();
    let top = totals.iter().map(|t| t.1.max(t.2)).fold(whole, f64::max) * 1.1;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            "Sharded bake: slowest worker's CPU s against N (one core each)",
            ("sans-serif", 18),
        )
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(52)
        .build_cartesian_2d(0.5f64..8.5, 0.0..top)
        .unwrap();
    chart
        .configure_mesh()
        .x_desc("workers N (machines)")
        .y_desc("seconds")
        .draw()
        .unwrap();
    let ideal: Vec<(f64, f64)> = (1..=8)
        .map(|n| (n as f64, replicated + (whole - replicated) / n as f64))
        .collect();
    chart
        .draw_series(LineSeries::new(ideal, &BLUE))
        .unwrap()
        .label("model R + S/N")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], BLUE));
    chart
        .draw_series(LineSeries::new(
            (1..=8).map(|n| (n as f64, replicated)),
            BLACK.mix(0.4),
        ))
        .unwrap()
        .label("replicated part R")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], BLACK.mix(0.4)));
    chart
        .draw_series(
            totals
                .iter()
                .map(|t| TriangleMarker::new((t.0 as f64, t.2), 7, GREEN.filled())),
        )
        .unwrap()
        .label("model with the measured split")
        .legend(|(x, y)| TriangleMarker::new((x + 8, y), 6, GREEN.filled()));
    chart
        .draw_series(
            totals
                .iter()
                .map(|t| Circle::new((t.0 as f64, t.1), 5, RED.filled())),
        )
        .unwrap()
        .label("measured: slowest worker")
        .legend(|(x, y)| Circle::new((x + 8, y), 4, RED.filled()));
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.9))
        .border_style(BLACK)
        .draw()
        .unwrap();
    root.present().unwrap();
}
