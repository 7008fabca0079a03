//! Load on the bake server over loopback: one editor sending 100 edits a second and 50
//! subscribers, one of them deliberately slow, plus probes (a viewer's websocket probes and
//! HTTP probes, half of them abandoned) and misbehaving clients arriving all the time (slow
//! headers, garbage, 32 MB messages before hello, clients that never read). Measures
//! edit→ack latency, edit→first-delta latency (the first delta carrying tiles at or after
//! the edit's epoch, seen by a fast subscriber), delta bandwidth, how far the slow
//! subscriber's deltas were coalesced, probes answered and refused, acknowledged edits
//! missing from the journal (lost), panics, and the process's resident memory over time
//! (server and clients share the process). A soak is a long run: `-- 600`.
//!
//! Prints a table, writes `target/bench/server-load.csv` (memory and traffic over time) and
//! `target/bench/server-load.svg` (also copied to `docs/plots/` when run with `--bench`).
//! Run: `cargo bench --bench server [-- SECONDS]`; under `cargo test` a 2-second smoke run.

use futures_util::{SinkExt, StreamExt};
use kiln::scene::demo;
use kiln::server::{start, ServeOptions};
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering::Relaxed};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio_tungstenite::tungstenite::Message;

type Ws =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

async fn connect(addr: std::net::SocketAddr, role: &str, token: Option<&str>) -> Ws {
    let (mut ws, _) = tokio_tungstenite::connect_async(format!("ws://{addr}/ws"))
        .await
        .unwrap();
    let mut hello = json!({"type": "hello", "id": 0, "protocol": [1], "role": role});
    if let Some(t) = token {
        hello["token"] = json!(t);
    }
    ws.send(Message::Text(hello.to_string().into()))
        .await
        .unwrap();
    loop {
        if let Some(Ok(Message::Text(t))) = ws.next().await {
            let v: Value = serde_json::from_str(t.as_str()).unwrap();
            assert_eq!(v["type"], "welcome", "{v}");
            return ws;
        }
    }
}

fn rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmRSS:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map_or(0.0, |kib| kib / 1024.0)
}

#[derive(Default)]
struct SubscriberStats {
    bytes: AtomicU64,
    frames: AtomicU64,
    updates: AtomicU64,
}

/// What the probing and misbehaving clients did.
#[derive(Default)]
struct Mischief {
    probes_answered: AtomicU64,
    probes_refused: AtomicU64,
    probes_abandoned: AtomicU64,
    misbehaving_clients: AtomicU64,
}

/// Probes and misbehaving clients until `stop`.
async fn make_mischief(
    addr: std::net::SocketAddr,
    stop: Arc<std::sync::atomic::AtomicBool>,
    m: Arc<Mischief>,
) {
    use tokio::io::AsyncWriteExt;
    let mut viewer = connect(addr, "viewer", None).await;
    let points = |n: usize| -> Vec<Value> {
        (0..n)
            .map(|i| json!({"position": [(i % 50) as f32 * 0.02 - 0.5, 0.01, 0.1], "normal": [0, 1, 0]}))
            .collect()
    };
    let ws_probe = json!({"type": "probe", "id": "p", "points": points(1000)}).to_string();
    let http_probe = json!({"points": points(5000)}).to_string();
    let mut round = 0u64;
    let mut held = Vec::new();
    while !stop.load(Relaxed) {
        round += 1;
        // A viewer's probe, waited for.
        viewer
            .send(Message::Text(ws_probe.clone().into()))
            .await
            .unwrap();
        loop {
            let Ok(Some(Ok(Message::Text(t)))) =
                tokio::time::timeout(Duration::from_secs(30), viewer.next()).await
            else {
                break;
            };
            let v: Value = serde_json::from_str(t.as_str()).unwrap();
            if v["id"] == "p" {
                if v["type"] == "probe_result" {
                    m.probes_answered.fetch_add(1, Relaxed);
                } else {
                    m.probes_refused.fetch_add(1, Relaxed);
                }
                break;
            }
        }
        // An HTTP probe, abandoned every other time.
        if let Ok(mut s) = tokio::net::TcpStream::connect(addr).await {
            let head = format!(
                "POST /probe HTTP/1.1\r\nHost: x\r\nConnection: close\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n",
                http_probe.len()
            );
            let _ = s.write_all(head.as_bytes()).await;
            let _ = s.write_all(http_probe.as_bytes()).await;
            if round % 2 == 0 {
                m.probes_abandoned.fetch_add(1, Relaxed);
            } else {
                use tokio::io::AsyncReadExt;
                let mut reply = Vec::new();
                let _ =
                    tokio::time::timeout(Duration::from_secs(30), s.read_to_end(&mut reply)).await;
                if reply.starts_with(b"HTTP/1.1 200") {
                    m.probes_answered.fetch_add(1, Relaxed);
                } else {
                    m.probes_refused.fetch_add(1, Relaxed);
                }
            }
        }
        // Misbehaving clients: a slow header, garbage, a 32 MB message before hello, a
        // client that sends and never reads. Some are held open a while.
        if let Ok(mut s) = tokio::net::TcpStream::connect(addr).await {
            let _ = s.write_all(b"GET /healthz HTTP/1.1\r\nHo").await;
            held.push(s);
        }
        if let Ok((mut ws, _)) = tokio_tungstenite::connect_async(format!("ws://{addr}/ws")).await {
            let _ = ws.send(Message::Text("{not json".into())).await;
            let mut frame = vec![0x81u8, 0x80 | 127];
            frame.extend_from_slice(&(32u64 << 20).to_be_bytes());
            frame.extend_from_slice(&[0, 0, 0, 0]);
            let _ = ws.send(Message::Binary(vec![0u8; 16].into())).await;
            drop(ws);
            if let Ok(mut raw) = tokio::net::TcpStream::connect(addr).await {
                let upgrade = "GET /ws HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n";
                let _ = raw.write_all(upgrade.as_bytes()).await;
                let _ = raw.write_all(&frame).await;
                let _ = raw.write_all(&vec![b' '; 1 << 20]).await;
            }
        }
        if let Ok((mut ws, _)) = tokio_tungstenite::connect_async(format!("ws://{addr}/ws")).await {
            let _ = ws
                .send(Message::Text(
                    r#"{"type":"hello","id":0,"protocol":[1],"role":"viewer"}"#.into(),
                ))
                .await;
            for i in 0..200 {
                let m = Message::Text(format!(r#"{{"type":"scene","id":{i}}}"#).into());
                if tokio::time::timeout(Duration::from_millis(5), ws.send(m))
                    .await
                    .is_err()
                {
                    break;
                }
            }
            // Never read: the server drops it at its send deadline.
            tokio::spawn(async move {
                tokio::time::sleep(Duration::from_secs(40)).await;
                drop(ws);
            });
        }
        m.misbehaving_clients.fetch_add(4, Relaxed);
        if held.len() > 20 {
            held.drain(..10);
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

fn percentile(v: &mut [f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[((v.len() - 1) as f64 * p).round() as usize]
}

/// Panics anywhere in the process (a task's panic is otherwise only printed).
static PANICS: AtomicU64 = AtomicU64::new(0);

fn main() {
    let hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        PANICS.fetch_add(1, Relaxed);
        hook(info);
    }));
    let benchmarking = std::env::args().any(|a| a == "--bench");
    let seconds: f64 = std::env::args()
        .skip(1)
        .find_map(|a| a.parse().ok())
        .unwrap_or(if benchmarking { 10.0 } else { 2.0 });
    let (subscribers, density) = if benchmarking { (50, 24.0) } else { (8, 8.0) };
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    runtime.block_on(run(seconds, subscribers, density, benchmarking));
}

async fn run(seconds: f64, subscribers: usize, density: f32, benchmarking: bool) {
    let mut settings = kiln::settings::BakeSettings::default();
    settings.atlas.texels_per_metre = density;
    settings.paths.paths = 20_000;
    settings.clusters.budget = 256;
    settings.accumulate.shadow_samples = 1;
    let mut options = ServeOptions::new(demo::cornell(), "demo:cornell", settings);
    options.limits.messages_per_second = 1000;
    let journal = std::env::temp_dir().join(format!("kiln-load-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&journal);
    options.journal = Some(journal.clone());
    let server = start(options).await.unwrap();
    let addr = server.addr;
    // Wait for the first bake.
    while !server
        .app
        .shared
        .published
        .read()
        .unwrap()
        .estimate
        .converged
    {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let rss_start = rss_mib();

    // Subscribers: index 0 is the slow one (reads a message, then sleeps 50 ms).
    let start_at = Instant::now();
    let stats: Vec<Arc<SubscriberStats>> = (0..subscribers)
        .map(|_| Arc::new(SubscriberStats::default()))
        .collect();
    // (arrival time, epoch) of every update with tiles, seen by subscriber 1 (fast).
    let deltas: Arc<Mutex<Vec<(f64, u64)>>> = Arc::default();
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let mut tasks = Vec::new();
    for (i, s) in stats.iter().enumerate() {
        let mut ws = connect(addr, "viewer", None).await;
        ws.send(Message::Text(
            json!({"type": "subscribe", "id": 1, "encoding": "f16"})
                .to_string()
                .into(),
        ))
        .await
        .unwrap();
        let (s, deltas, stop) = (s.clone(), deltas.clone(), stop.clone());
        tasks.push(tokio::spawn(async move {
            while !stop.load(Relaxed) {
                let Ok(Some(Ok(m))) =
                    tokio::time::timeout(Duration::from_millis(200), ws.next()).await
                else {
                    continue;
                };
                match m {
                    Message::Binary(b) => {
                        s.bytes.fetch_add(b.len() as u64, Relaxed);
                        s.frames.fetch_add(1, Relaxed);
                    }
                    Message::Text(t) => {
                        s.bytes.fetch_add(t.len() as u64, Relaxed);
                        let v: Value = serde_json::from_str(t.as_str()).unwrap();
                        if v["type"] == "update" {
                            s.updates.fetch_add(1, Relaxed);
                            if i == 1 && v["frames"].as_u64() > Some(0) {
                                deltas.lock().unwrap().push((
                                    start_at.elapsed().as_secs_f64(),
                                    v["epoch"].as_u64().unwrap(),
                                ));
                            }
                        }
                    }
                    _ => {}
                }
                if i == 0 {
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
            }
        }));
    }

    // The editor: 100 edits a second, moving the short box back and forth.
    let editor = connect(addr, "editor", Some(&server.token)).await;
    let (mut tx, mut rx) = editor.split();
    let sent: Arc<Mutex<BTreeMap<u64, f64>>> = Arc::default();
    let acks: Arc<Mutex<Vec<(u64, f64, u64)>>> = Arc::default();
    let reader = {
        let acks = acks.clone();
        let stop = stop.clone();
        tokio::spawn(async move {
            while !stop.load(Relaxed) {
                let Ok(Some(Ok(Message::Text(t)))) =
                    tokio::time::timeout(Duration::from_millis(200), rx.next()).await
                else {
                    continue;
                };
                let v: Value = serde_json::from_str(t.as_str()).unwrap();
                if v["type"] == "ack" {
                    acks.lock().unwrap().push((
                        v["id"].as_u64().unwrap(),
                        start_at.elapsed().as_secs_f64(),
                        v["epoch"].as_u64().unwrap(),
                    ));
                }
            }
        })
    };
    let mischief = Arc::new(Mischief::default());
    let mischief_task = tokio::spawn(make_mischief(addr, stop.clone(), mischief.clone()));
    let mut samples = Vec::new();
    let mut tick = tokio::time::interval(Duration::from_millis(10));
    let edits = (seconds * 100.0) as u64;
    for i in 0..edits {
        tick.tick().await;
        let x = 0.4 - 0.3 * ((i % 20) as f32 / 20.0);
        let m = json!({"type": "edit", "id": i, "edit": {"edit": "move_object", "object": 6,
            "transform": {"translation": [x, 0.3, 0.35]}}});
        sent.lock()
            .unwrap()
            .insert(i, start_at.elapsed().as_secs_f64());
        tx.send(Message::Text(m.to_string().into())).await.unwrap();
        if i % 25 == 0 {
            let bytes: u64 = stats.iter().map(|s| s.bytes.load(Relaxed)).sum();
            samples.push((start_at.elapsed().as_secs_f64(), rss_mib(), bytes));
        }
    }
    // Let the last acks and deltas arrive.
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let elapsed = start_at.elapsed().as_secs_f64();
    stop.store(true, Relaxed);
    for t in tasks {
        let _ = t.await;
    }
    let _ = reader.await;
    let _ = mischief_task.await;
    let healthy = {
        let p = server.app.shared.published.read().unwrap();
        p.seq > 0
    };
    let metrics = server.app.shared.metrics.render();
    server.stop().await;
    // Every acknowledged edit must be in the journal.
    let journaled = kiln::journal::read_edits_file(&journal.join("edits.jsonl"))
        .map_or(0, |l| l.edits.len() as u64);
    let _ = std::fs::remove_dir_all(&journal);

    let sent = sent.lock().unwrap();
    let acks = acks.lock().unwrap();
    let lost = (acks.len() as u64).saturating_sub(journaled);
    let panics = PANICS.load(Relaxed);
    let mut ack_ms: Vec<f64> = acks
        .iter()
        .filter_map(|(id, t, _)| sent.get(id).map(|s| (t - s) * 1e3))
        .collect();
    let deltas = deltas.lock().unwrap();
    let mut delta_ms: Vec<f64> = acks
        .iter()
        .filter_map(|(id, _, epoch)| {
            let s = *sent.get(id)?;
            deltas
                .iter()
                .find(|(t, e)| e >= epoch && *t >= s)
                .map(|(t, _)| (t - s) * 1e3)
        })
        .collect();
    let fast_bytes: Vec<u64> = stats[1..].iter().map(|s| s.bytes.load(Relaxed)).collect();
    let total_bytes: u64 = stats.iter().map(|s| s.bytes.load(Relaxed)).sum();
    let slow = &stats[0];
    let fast_updates = stats[1..]
        .iter()
        .map(|s| s.updates.load(Relaxed))
        .sum::<u64>() as f64
        / (subscribers - 1) as f64;
    let rss_peak = samples.iter().map(|s| s.1).fold(rss_start, f64::max);
    let rss_end = samples.last().map_or(rss_start, |s| s.1);
    let metric = |name: &str| {
        metrics
            .lines()
            .find(|l| l.starts_with(name))
            .and_then(|l| l.split_whitespace().last())
            .unwrap_or("?")
            .to_string()
    };
    println!("server load: cornell at {density} texels/m, {subscribers} subscribers (1 slow), {edits} edits in {seconds} s, on loopback");
    println!(
        "{:<44} {:>12}",
        "edits sent / acked",
        format!("{} / {}", edits, acks.len())
    );
    println!(
        "{:<44} {:>12.2}",
        "edit→ack ms p50",
        percentile(&mut ack_ms, 0.5)
    );
    println!(
        "{:<44} {:>12.2}",
        "edit→ack ms p99",
        percentile(&mut ack_ms, 0.99)
    );
    println!(
        "{:<44} {:>12.2}",
        "edit→first delta ms p50",
        percentile(&mut delta_ms, 0.5)
    );
    println!(
        "{:<44} {:>12.2}",
        "edit→first delta ms p99",
        percentile(&mut delta_ms, 0.99)
    );
    println!("{:<44} {:>12}", "edits with a delta seen", delta_ms.len());
    println!(
        "{:<44} {:>12.1}",
        "delta bandwidth, all subscribers (KiB/s)",
        total_bytes as f64 / 1024.0 / elapsed
    );
    println!(
        "{:<44} {:>12.1}",
        "per fast subscriber (KiB/s, mean)",
        fast_bytes.iter().sum::<u64>() as f64 / fast_bytes.len() as f64 / 1024.0 / elapsed
    );
    println!(
        "{:<44} {:>12.1}",
        "updates per fast subscriber", fast_updates
    );
    println!(
        "{:<44} {:>12}",
        "updates to the slow subscriber",
        slow.updates.load(Relaxed)
    );
    println!(
        "{:<44} {:>12}",
        "engine steps / publications",
        format!(
            "{} / {}",
            metric("kiln_steps_total"),
            metric("kiln_publications_total")
        )
    );
    println!(
        "{:<44} {:>12}",
        "resident memory MiB start / peak / end",
        format!("{rss_start:.0} / {rss_peak:.0} / {rss_end:.0}")
    );
    println!(
        "{:<44} {:>12}",
        "probes answered / refused / abandoned",
        format!(
            "{} / {} / {}",
            mischief.probes_answered.load(Relaxed),
            mischief.probes_refused.load(Relaxed),
            mischief.probes_abandoned.load(Relaxed)
        )
    );
    println!(
        "{:<44} {:>12}",
        "probes the server stopped / refused busy",
        format!(
            "{} / {}",
            metric("kiln_probes_cancelled_total"),
            metric("kiln_probes_refused_total")
        )
    );
    println!(
        "{:<44} {:>12}",
        "misbehaving clients / connections refused",
        format!(
            "{} / {}",
            mischief.misbehaving_clients.load(Relaxed),
            metric("kiln_connections_refused_total")
        )
    );
    println!(
        "{:<44} {:>12}",
        "acked edits journaled / lost",
        format!("{journaled} / {lost}")
    );
    println!("{:<44} {:>12}", "panics", panics);

    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("target/bench");
    std::fs::create_dir_all(&dir).unwrap();
    let mut csv = String::from("seconds,rss_mib,subscriber_bytes_total\n");
    for (t, r, b) in &samples {
        csv.push_str(&format!("{t:.3},{r:.1},{b}\n"));
    }
    std::fs::write(dir.join("server-load.csv"), csv).unwrap();
    let svg = dir.join("server-load.svg");
    plot(&svg, &samples, &ack_ms, &delta_ms);
    if benchmarking {
        let docs = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/plots");
        std::fs::create_dir_all(&docs).unwrap();
        std::fs::copy(&svg, docs.join("server-load.svg")).unwrap();
    }
    assert_eq!(acks.len() as u64, edits, "every edit was acknowledged");
    assert_eq!(lost, 0, "acknowledged edits missing from the journal");
    assert_eq!(panics, 0, "panics");
    assert!(healthy);
    assert!(
        slow.updates.load(Relaxed) as f64 <= fast_updates,
        "the slow subscriber's deltas were coalesced"
    );
}

fn plot(path: &std::path::Path, samples: &[(f64, f64, u64)], ack_ms: &[f64], delta_ms: &[f64]) {
    use plotters::prelude::*;
    let root = SVGBackend::new(path, (1200, 420)).into_drawing_area();
    root.fill(&WHITE).unwrap();
    let (left, right) = root.split_horizontally(600);
    let t_max = samples.last().map_or(1.0, |s| s.0).max(1e-3);
    let m_max = samples.iter().map(|s| s.1).fold(1.0, f64::max) * 1.2;
    let mut chart = ChartBuilder::on(&left)
        .caption("resident memory (MiB) over the run", ("sans-serif", 16))
        .margin(8)
        .x_label_area_size(28)
        .y_label_area_size(48)
        .build_cartesian_2d(0.0..t_max, 0.0..m_max)
        .unwrap();
    chart.configure_mesh().x_desc("s").draw().unwrap();
    chart
        .draw_series(LineSeries::new(samples.iter().map(|s| (s.0, s.1)), &BLUE))
        .unwrap();
    // Latency distributions as sorted curves (fraction of edits at or under x ms).
    let mut a = ack_ms.to_vec();
    let mut d = delta_ms.to_vec();
    a.sort_by(|x, y| x.partial_cmp(y).unwrap());
    d.sort_by(|x, y| x.partial_cmp(y).unwrap());
    let x_max = a.iter().chain(&d).copied().fold(1.0, f64::max) * 1.05;
    let mut chart = ChartBuilder::on(&right)
        .caption(
            "latency CDF (ms): edit→ack (blue), edit→first delta (red)",
            ("sans-serif", 16),
        )
        .margin(8)
        .x_label_area_size(28)
        .y_label_area_size(48)
        .build_cartesian_2d(0.0..x_max, 0.0..1.0)
        .unwrap();
    chart.configure_mesh().x_desc("ms").draw().unwrap();
    for (v, color) in [(&a, BLUE), (&d, RED)] {
        let n = v.len().max(1) as f64;
        chart
            .draw_series(LineSeries::new(
                v.iter().enumerate().map(|(i, x)| (*x, (i + 1) as f64 / n)),
                &color,
            ))
            .unwrap();
    }
    root.present().unwrap();
}
