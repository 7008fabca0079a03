//! The journal in NATS JetStream (issue 20, first part), against a real `nats-server -js`:
//! every acknowledged edit is in the stream, in the journal's record format; a server
//! SIGKILLed mid-session and restarted on the same log restores every acknowledged edit and
//! converges to the lightmap of a server that ran them uninterrupted; a log recorded on
//! another scene is refused.
//!
//! Needs `nats-server` (Debian's package; `scripts/test.sh` installs it); without it the
//! test says so and passes, except under CI (`CI` set), where it is a failure.

mod server_support;

use serde_json::json;
use server_support::nats::{
    nats_server, sharded_edits, spawn_listening_worker, spawn_worker, start_nats, Nats,
};
use server_support::*;
use std::ffi::OsStr;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Stdio};
use std::time::{Duration, Instant};

const TOKEN: &str = "nats-test-token-0123456789";

/// What a test runs in: its directory (the editors' token in `token` there) and a
/// `nats-server -js` storing in it. None, after saying why, where there is no nats-server
/// (a failure under CI).
async fn setup(name: &str) -> Option<(PathBuf, PathBuf, Nats)> {
    let Some(bin) = nats_server() else {
        assert!(
            std::env::var("CI").is_err(),
            "CI must have nats-server (scripts/test.sh installs it)"
        );
        eprintln!("skipped: no nats-server (apt-get install nats-server)");
        return None;
    };
    let base = std::env::temp_dir().join(format!("kiln-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    std::fs::create_dir_all(&base).unwrap();
    let token_file = base.join("token");
    std::fs::write(&token_file, format!("{TOKEN}\n")).unwrap();
    let nats = start_nats(&bin, &base.join("nats")).await;
    Some((base, token_file, nats))
}

fn spawn(nats: &str, demo: &str, token_file: &Path, stderr: &Path) -> (Child, SocketAddr) {
    let log = std::fs::File::create(stderr).unwrap();
    let mut args = small_bake(demo, "4");
    args.extend(["--nats", nats, "--nats-log", "crash-test"]);
    let mut args: Vec<&OsStr> = args.iter().map(OsStr::new).collect();
    args.extend([OsStr::new("--token-file"), token_file.as_os_str()]);
    spawn_serve(&args, Stdio::from(log))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_killed_server_restarts_on_its_nats_log_and_converges_to_the_same_lightmap() {
    let Some((base, token_file, nats)) = setup("nats").await else {
        return;
    };
    let token = TOKEN;
    let stderr = base.join("serve.log");

    let (mut child, addr) = spawn(&nats.url, "cornell", &token_file, &stderr);
    let acked = acknowledged_then_killed(addr, token, &mut child).await;

    // The stream holds the journal's records: what `kiln replay` would read from a file.
    let (origin, scene, log) = kiln::journal::nats::read(&nats.url, "crash-test")
        .await
        .unwrap()
        .expect("the log exists");
    assert_eq!(origin.scene, "demo:cornell");
    assert!(scene.is_none(), "a demo scene has no file to keep");
    let logged = log.edits.len() as u64;
    assert!(
        logged >= acked,
        "{logged} edits in the stream, {acked} acknowledged"
    );
    assert_eq!(
        log.records, logged,
        "one record per edit sent one at a time"
    );
    assert_eq!(
        log.edits[0].edit,
        serde_json::from_value(session_edit(0)["edit"].clone()).unwrap()
    );

    // Restarted on the same log: every edit in it comes back.
    let (mut child, addr) = spawn(&nats.url, "cornell", &token_file, &stderr);
    let h = wait_converged(addr).await;
    assert_eq!(h["journal_length"].as_u64().unwrap(), logged);
    assert_eq!(
        h["epoch"].as_u64().unwrap(),
        logged,
        "one epoch per restored edit"
    );
    let (_, restarted) = server_page(addr, 0).await;
    // It appends after them.
    let mut editor = Client::connect(addr).await;
    editor.hello("editor", Some(token)).await;
    let r = editor.request(session_edit(20)).await;
    assert_eq!(r["type"], "ack", "{r}");
    assert_eq!(r["journal_length"].as_u64().unwrap(), logged + 1);
    // An upload would start the journal over, which the log in NATS cannot do yet: refused,
    // nothing changed.
    let glb =
        std::fs::read(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/cornell_point.glb"))
            .unwrap();
    let auth = format!("Bearer {token}");
    let (status, _, body) =
        http_request_with(addr, "PUT", "/scene", &[("Authorization", &auth)], &glb).await;
    let body = String::from_utf8_lossy(&body);
    assert!(status >= 400 && body.contains("NATS"), "{status} {body}");
    assert_eq!(
        health(addr).await["accepted_epoch"].as_u64(),
        Some(logged + 1)
    );
    child.kill().unwrap();
    child.wait().unwrap();

    // The same edits, uninterrupted, without NATS.
    let (mut child, addr) = {
        let log = std::fs::File::create(base.join("reference.log")).unwrap();
        let args = small_bake("cornell", "4");
        let mut args: Vec<&OsStr> = args.iter().map(OsStr::new).collect();
        args.extend([OsStr::new("--token-file"), token_file.as_os_str()]);
        spawn_serve(&args, Stdio::from(log))
    };
    let mut editor = Client::connect(addr).await;
    editor.hello("editor", Some(token)).await;
    for i in 0..logged as usize {
        assert_eq!(editor.request(session_edit(i)).await["type"], "ack");
    }
    wait_converged(addr).await;
    let (_, reference) = server_page(addr, 0).await;
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(
        bits(&restarted) == bits(&reference),
        "restarted lightmap differs"
    );
    assert!(restarted.iter().flatten().any(|&x| x > 0.0));

    // The log belongs to the cornell: a server on another scene is refused, naming both.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_kiln"))
        .args([
            "serve",
            "--listen",
            "127.0.0.1:0",
            "--demo",
            "furnace",
            "--device",
            "cpu",
        ])
        .args(["--nats", &nats.url, "--nats-log", "crash-test"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let said = String::from_utf8_lossy(&out.stderr);
    assert!(
        said.contains("crash-test")
            && said.contains("demo:cornell")
            && said.contains("demo:furnace"),
        "{said}"
    );
    drop(nats);
    std::fs::remove_dir_all(&base).unwrap();
}

/// A front server of a sharded bake of the cornell at 16 texels/m on log `key`.
fn spawn_front(
    nats: &str,
    key: &str,
    shards: u32,
    token_file: &Path,
    log: &Path,
) -> (Child, SocketAddr) {
    let shards = shards.to_string();
    let mut front_args = small_bake("cornell", "16");
    front_args.extend(["--nats", nats, "--nats-log", key, "--shards", &shards]);
    let mut args: Vec<&OsStr> = front_args.iter().map(OsStr::new).collect();
    args.extend([OsStr::new("--token-file"), token_file.as_os_str()]);
    spawn_serve(&args, Stdio::from(std::fs::File::create(log).unwrap()))
}

/// Kills the workers, the front and NATS, and removes the test's directory.
fn stop(workers: Vec<Child>, mut front: Child, nats: Nats, base: &Path) {
    for mut w in workers {
        let _ = w.kill();
        let _ = w.wait();
    }
    front.kill().unwrap();
    front.wait().unwrap();
    drop(nats);
    std::fs::remove_dir_all(base).unwrap();
}

/// Sends `edits` to the server at `addr` as an editor, each acknowledged.
async fn send_edits(addr: SocketAddr, edits: &[serde_json::Value]) {
    let mut editor = Client::connect(addr).await;
    editor.hello("editor", Some(TOKEN)).await;
    for (i, e) in edits.iter().enumerate() {
        let r = editor
            .request(json!({"type": "edit", "id": i, "edit": e}))
            .await;
        assert_eq!(r["type"], "ack", "{r}");
    }
}

/// One engine on log `key`'s scene and settings with `edits`, converged.
async fn one_engine(nats: &str, key: &str, edits: &[serde_json::Value]) -> kiln::engine::Engine {
    let (origin, _, _) = kiln::journal::nats::read(nats, key).await.unwrap().unwrap();
    let settings = kiln::settings::BakeSettings::from_origin_text(&origin.settings).unwrap();
    let mut one = kiln::engine::Engine::new(
        kiln::scene::demo::cornell(),
        settings,
        kiln::accumulate::Backend::Cpu,
    )
    .unwrap();
    for e in edits {
        one.apply(&serde_json::from_value(e.clone()).unwrap())
            .unwrap();
    }
    one.run_to_convergence(kiln::engine::StepBudget::default(), 10_000)
        .unwrap();
    one
}

/// The front serves one engine's lightmap: every page's EXR, the dilated view alike.
async fn assert_front_serves(addr: SocketAddr, one: &kiln::engine::Engine) {
    assert!(one.atlas().pages.len() > 1);
    for p in 0..one.atlas().pages.len() {
        let (_, served) = server_page(addr, p).await;
        let view = kiln::lightmap::export::page_view(one.lightmap(), one.atlas(), p);
        assert!(
            bits(&served) == bits(&view),
            "page {p} as the front serves it"
        );
    }
}

/// A tile as a worker published it.
struct HeldTile {
    /// The worker's process id.
    from: u32,
    sums: kiln::sharding::bus::TileSums,
}

/// Three `kiln worker`s follow a server's log in NATS, each baking a third of the tiles; one
/// is SIGKILLed part way and started again (it bakes from the log's start). The tiles they
/// publish, put together, equal one engine's lightmap of the same edits bit for bit, and the
/// front (`--shards 3`, accumulating nothing) serves exactly that once it says converged:
/// what `kiln bake --nats` writes for the log's final scene.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn workers_on_the_bus_bake_their_shards_of_one_lightmap() {
    use futures_util::StreamExt;
    use std::collections::BTreeMap;
    let Some((base, token_file, nats)) = setup("nats-workers").await else {
        return;
    };
    let (front, addr) = spawn_front(
        &nats.url,
        "sharded",
        3,
        &token_file,
        &base.join("front.log"),
    );
    // What the workers publish, from before the first of them starts.
    let bus = async_nats::connect(nats.url.as_str()).await.unwrap();
    let mut messages = bus.subscribe("kiln.sharded.>").await.unwrap();
    let worker = |i: u32| {
        let shard = format!("{i}/3");
        let log = base.join(format!("worker{i}.log"));
        spawn_worker(&nats.url, "sharded", &["--shard", &shard], &log)
    };
    let mut workers: Vec<Child> = (0..3).map(worker).collect();
    let edits = sharded_edits();
    send_edits(addr, &edits).await;

    let mut tiles: BTreeMap<(u32, u32, u32), HeldTile> = BTreeMap::new();
    let mut dead: Option<u32> = None;
    let mut status: BTreeMap<u64, serde_json::Value> = BTreeMap::new();
    let (mut bus_bytes, mut bus_messages) = (0usize, 0usize);
    let mut restarted = false;
    let start = Instant::now();
    loop {
        let m = tokio::time::timeout(DEADLINE, messages.next())
            .await
            .expect("the workers went quiet")
            .unwrap();
        // The journal's records travel on the bus too (kiln.sharded.edits).
        bus_bytes += m.payload.len();
        bus_messages += 1;
        if m.subject.as_str() == "kiln.sharded.status" {
            let s: serde_json::Value = serde_json::from_slice(&m.payload).unwrap();
            let shard = s["shard"][0].as_u64().unwrap();
            // Shard 1 is killed once it has started baking, and started again: what the
            // dead one published (some of it still on its way) no longer counts.
            if shard == 1 && !restarted {
                dead = Some(workers[1].id());
                workers[1].kill().unwrap();
                workers[1].wait().unwrap();
                workers[1] = worker(1);
                restarted = true;
                continue;
            }
            if Some(s["worker"].as_u64().unwrap() as u32) == dead {
                continue;
            }
            status.insert(shard, s);
            let done = status.len() == 3
                && status
                    .values()
                    .all(|s| s["converged"] == true && s["records"] == edits.len());
            if done {
                break;
            }
        } else if m.subject.starts_with("kiln.sharded.tiles.") {
            let from: u32 = m
                .headers
                .as_ref()
                .unwrap()
                .get("Kiln-Worker")
                .unwrap()
                .as_str()
                .parse()
                .unwrap();
            if Some(from) == dead {
                continue;
            }
            let t = kiln::sharding::bus::TileSums::decode(&m.payload).unwrap();
            tiles.insert(
                (t.tile.page, t.tile.x, t.tile.y),
                HeldTile { from, sums: t },
            );
        }
        assert!(start.elapsed() < DEADLINE, "not converged: {status:?}");
    }
    assert!(restarted);
    // The front converges with its shards: every one said so on every record.
    let h = wait_converged(addr).await;
    assert_eq!(h["epoch"].as_u64(), Some(edits.len() as u64), "{h}");

    // One engine, the same scene, settings and edits.
    let one = one_engine(&nats.url, "sharded", &edits).await;
    let mut compared = 0;
    for (p, page) in one.atlas().pages.iter().enumerate() {
        let want = &one.lightmap().pages[p].sums;
        let mut got = vec![[0i64; 3]; want.len()];
        for ((tp, tx, ty), t) in &tiles {
            let s = &t.sums;
            if *tp as usize != p || Some(t.from) == dead {
                continue;
            }
            for y in 0..s.height {
                for x in 0..s.width {
                    let i = (ty * 64 + y) * page.width + tx * 64 + x;
                    got[i as usize] = s.sums[(y * s.width + x) as usize];
                }
            }
        }
        let differing = got.iter().zip(want).filter(|(g, w)| g != w).count();
        assert_eq!(
            differing, 0,
            "page {p}: texels on the bus differing from one engine's"
        );
        compared += want.len();
    }
    assert!(one.atlas().pages.len() > 1 && compared > 0);
    assert_front_serves(addr, &one).await;
    // And what a single-process `kiln bake` of the log's final scene writes.
    let out = base.join("bake.exr");
    let baked = std::process::Command::new(env!("CARGO_BIN_EXE_kiln"))
        .args([
            "bake",
            "--nats",
            &nats.url,
            "--nats-log",
            "sharded",
            "--device",
            "cpu",
        ])
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        baked.status.success(),
        "{}",
        String::from_utf8_lossy(&baked.stderr)
    );
    for p in 0..one.atlas().pages.len() {
        let (_, served) = server_page(addr, p).await;
        let file = kiln::lightmap::export::page_path(&out, p);
        let (_, _, written) = kiln::lightmap::export::read_exr(&file).unwrap();
        assert!(
            bits(&written) == bits(&served),
            "page {p}: kiln bake --nats against the front"
        );
    }
    // A log that is not there, or a flag its origin fixes, is refused by name.
    for (flags, says) in [
        (vec!["--nats-log", "nosuch"], "no such log"),
        (vec!["--nats-log", "sharded", "--paths", "100"], "--paths"),
    ] {
        let refused = std::process::Command::new(env!("CARGO_BIN_EXE_kiln"))
            .args(["bake", "--nats", &nats.url, "--device", "cpu"])
            .args(flags)
            .arg("--out")
            .arg(base.join("refused.exr"))
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&refused.stderr);
        assert!(
            !refused.status.success() && stderr.contains(says),
            "{stderr}"
        );
    }
    let evaluations: Vec<u64> = status
        .values()
        .map(|s| s["evaluations"].as_u64().unwrap())
        .collect();
    println!(
        "bus: {bus_messages} messages, {bus_bytes} bytes for {} edits; evaluations per shard {evaluations:?}",
        edits.len()
    );
    stop(workers, front, nats, &base);
}

/// Four workers take the three shards through leases; the fourth waits. Once the worker of
/// shard 1 has converged on the first two edits and written its snapshot, it is SIGKILLed
/// and the third edit sent: its lease expires, the waiting one takes the shard over from the
/// snapshot (it evaluates no texel for the first two edits), and the front converges to one
/// engine's lightmap of all three bit for bit.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_waiting_worker_takes_over_a_dead_ones_lease() {
    use futures_util::StreamExt;
    use std::collections::BTreeMap;
    let Some((base, token_file, nats)) = setup("nats-leases").await else {
        return;
    };
    let (front, addr) = spawn_front(&nats.url, "leased", 3, &token_file, &base.join("front.log"));
    let bus = async_nats::connect(nats.url.as_str()).await.unwrap();
    let mut status = bus.subscribe("kiln.leased.status").await.unwrap();
    let (mut workers, ports): (Vec<Child>, Vec<SocketAddr>) = (0..4)
        .map(|i| {
            let log = base.join(format!("worker{i}.log"));
            spawn_listening_worker(
                &nats.url,
                "leased",
                &[
                    "--shards",
                    "3",
                    "--lease-seconds",
                    "2",
                    "--snapshot-seconds",
                    "0.2",
                ],
                &log,
            )
        })
        .unzip();
    let edits = sharded_edits();
    send_edits(addr, &edits[..2]).await;
    // Who holds which shard, from their statuses.
    let mut holder: BTreeMap<u64, u32> = BTreeMap::new();
    let start = Instant::now();
    while holder.len() < 3 {
        let m = tokio::time::timeout(DEADLINE, status.next())
            .await
            .unwrap()
            .unwrap();
        let s: kiln::sharding::bus::Status = serde_json::from_slice(&m.payload).unwrap();
        holder.insert(s.shard[0] as u64, s.worker);
        assert!(start.elapsed() < DEADLINE);
    }
    let dead = holder[&1];
    // The one that holds no shard stands by, healthy; the others say what they hold.
    let mut standing_by = 0;
    for (w, port) in workers.iter().zip(&ports) {
        let (status, _, body) = http_get(*port, "/healthz").await;
        assert_eq!(status, 200);
        let h: serde_json::Value = serde_json::from_slice(&body).unwrap();
        match holder.iter().find(|(_, &pid)| pid == w.id()) {
            Some((&shard, _)) => assert_eq!(h["shard"], json!([shard, 3]), "{h}"),
            None => {
                assert!(h["shard"].is_null(), "{h}");
                standing_by += 1;
            }
        }
    }
    assert_eq!(standing_by, 1);
    let i = workers.iter().position(|w| w.id() == dead).unwrap();
    // Its snapshot of the first two edits is written.
    loop {
        let (_, _, body) = http_get(ports[i], "/healthz").await;
        let h: serde_json::Value = serde_json::from_slice(&body).unwrap();
        if h["snapshot_record"] == 2 {
            break;
        }
        assert!(start.elapsed() < DEADLINE, "no snapshot: {h}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    workers[i].kill().unwrap();
    workers[i].wait().unwrap();
    send_edits(addr, &edits[2..]).await;
    // Another worker (the one that waited) bakes shard 1 now.
    let taken_by = loop {
        let m = tokio::time::timeout(DEADLINE, status.next())
            .await
            .unwrap()
            .unwrap();
        let s: kiln::sharding::bus::Status = serde_json::from_slice(&m.payload).unwrap();
        if s.shard[0] == 1 && s.worker != dead {
            assert_eq!(s.resumed_from, Some(2), "it starts from the snapshot");
            break s.worker;
        }
        assert!(start.elapsed() < DEADLINE, "no worker took shard 1 over");
    };
    assert!(
        !holder.values().any(|&w| w == taken_by),
        "the waiting worker took it"
    );
    let h = wait_converged(addr).await;
    assert_eq!(h["epoch"].as_u64(), Some(edits.len() as u64), "{h}");
    let one = one_engine(&nats.url, "leased", &edits).await;
    assert_front_serves(addr, &one).await;
    // The one that took over reports it; its counters are Prometheus text.
    let port = ports[workers.iter().position(|w| w.id() == taken_by).unwrap()];
    let (_, _, body) = http_get(port, "/healthz").await;
    let h: serde_json::Value = serde_json::from_slice(&body).unwrap();
    assert_eq!(
        (&h["shard"], &h["converged"], &h["records"]),
        (&json!([1, 3]), &json!(true), &json!(edits.len())),
        "{h}"
    );
    let (_, _, body) = http_get(port, "/metrics").await;
    let text = String::from_utf8(body).unwrap();
    let value = |name: &str| {
        text.lines()
            .find_map(|l| l.strip_prefix(&format!("{name} ")))
            .and_then(|v| v.parse::<u64>().ok())
            .unwrap_or_else(|| panic!("no {name} in {text}"))
    };
    assert_eq!(h["resumed_from_record"], 2, "{h}");
    assert_eq!(value("kiln_worker_shard_index"), 1);
    assert_eq!(value("kiln_worker_resumed_record"), 2);
    assert!(value("kiln_worker_evaluations_total") > 0);
    assert!(value("kiln_worker_tiles_published_total") > 0);
    stop(workers, front, nats, &base);
}
