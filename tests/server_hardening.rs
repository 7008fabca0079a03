//! Attacks on the server that once got through (issue 17), each reproduced against a real
//! server over a real websocket: acknowledged edits must never be lost.

mod server_support;

use futures_util::{SinkExt, StreamExt};
use kiln::scene::demo;
use kiln::server::{start, ConnectionLimits, ServeOptions};
use serde_json::{json, Value};
use server_support::*;
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

/// Short deadlines, so the tests see them pass.
fn quick_limits() -> ConnectionLimits {
    ConnectionLimits {
        max_connections: 200,
        max_per_address: 100,
        header_timeout: Duration::from_millis(800),
        hello_timeout: Duration::from_millis(800),
        idle_timeout: Duration::from_secs(60),
        send_timeout: Duration::from_millis(800),
    }
}

/// Options for the Cornell box at the test settings.
fn cornell() -> ServeOptions {
    ServeOptions::new(demo::cornell(), "demo:cornell", settings())
}

/// A Cornell server with [`quick_limits`].
async fn quick_server() -> kiln::server::Running {
    let mut options = cornell();
    options.connections = quick_limits();
    start(options).await.unwrap()
}

/// Reads from a raw socket until the server closes it; the seconds that took, or None if
/// it stayed open past `limit`.
async fn closed_within(s: &mut tokio::net::TcpStream, limit: Duration) -> Option<f64> {
    let start = Instant::now();
    let mut buf = [0u8; 65536];
    loop {
        let left = limit.checked_sub(start.elapsed())?;
        match tokio::time::timeout(left, s.read(&mut buf)).await {
            Err(_) => return None,
            Ok(Ok(0)) | Ok(Err(_)) => return Some(start.elapsed().as_secs_f64()),
            Ok(Ok(_)) => {}
        }
    }
}

/// A downlight of our own (LM-63-2002): 100 cd straight down, 80 at 45°, none sideways.
const DOWNLIGHT: &str = "IESNA:LM-63-2002\n[TEST] kiln hardening test\nTILT=NONE\n1 1000 1 3 1 1 2 0 0 0\n1 1 10\n0 45 90\n0\n100 80 0\n";

/// `set_profile` is built on the scene every acknowledged edit leaves, not on the one the
/// busy engine last published: a profile set right after an intensity change keeps the new
/// intensity (it used to put the old one back, in the lightmap and in the journal), and a
/// profile set on a light created a moment before finds it (it used to say `unknown_id`).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn set_profile_builds_on_every_acknowledged_edit() {
    let base = std::env::temp_dir().join(format!("kiln-hardening-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let assets = base.join("assets");
    std::fs::create_dir_all(&assets).unwrap();
    std::fs::write(assets.join("downlight.ies"), DOWNLIGHT).unwrap();
    let mut options = ServeOptions::new(demo::cornell(), "demo:cornell", settings());
    options.journal = Some(base.join("journal"));
    options.assets = Some(assets);
    let server = start(options).await.unwrap();
    let addr = server.addr;
    wait_converged(addr).await;
    let mut e = Client::connect(addr).await;
    assert_eq!(
        e.hello("editor", Some(&server.token)).await["type"],
        "welcome"
    );
    // Long steps, so the engine is busy stepping while the edits below are acknowledged.
    let r = e
        .request(
            json!({"type": "settings", "id": "s", "step_paths": 1 << 20, "step_updates": 4096}),
        )
        .await;
    assert_eq!(r["type"], "settings", "{r}");
    let moved = e
        .request(
            json!({"type": "edit", "id": "w", "edit": {"edit": "move_object", "object": 6,
            "transform": {"translation": [0.1, 0.3, 0.35]}}}),
        )
        .await;
    assert_eq!(moved["type"], "ack", "{moved}");
    // Pipelined: none waits for the one before.
    let lamp = json!({"name": "lamp", "position": [0.3, 1.0, 0.2], "rotation": [0, 0, 0, 1],
        "aperture": {"shape": "point"}, "profile": {"kind": "isotropic"},
        "intensity": {"lumens": 800.0}, "color": [1.0, 1.0, 1.0]});
    for m in [
        json!({"type": "edit", "id": "m", "edit": {"edit": "modify_light", "light": 0,
            "change": {"intensity": {"lumens": 5000.0}}}}),
        json!({"type": "set_profile", "id": "p", "light": 0, "asset": "downlight.ies"}),
        json!({"type": "edit", "id": "a", "edit": {"edit": "add_light", "light": lamp}}),
        json!({"type": "set_profile", "id": "q", "light": 1, "asset": "downlight.ies"}),
    ] {
        e.send(m).await;
    }
    let mut replies = Vec::new();
    while replies.len() < 4 {
        if let Incoming::Text(m) = e.next().await {
            if ["m", "p", "a", "q"].contains(&m["id"].as_str().unwrap_or("")) {
                replies.push(m);
            }
        }
    }
    for r in &replies {
        assert_eq!(r["type"], "ack", "{r}");
    }
    wait_converged(addr).await;
    let scene = e.request(json!({"type": "scene", "id": "sc"})).await;
    let light = |id: u64| -> Value {
        scene["lights"]
            .as_array()
            .unwrap()
            .iter()
            .find(|l| l["id"] == id)
            .map(|l| l["light"].clone())
            .unwrap_or_else(|| panic!("no light {id} in {scene}"))
    };
    assert_eq!(
        light(0)["intensity"],
        json!({"lumens": 5000.0}),
        "{}",
        light(0)
    );
    assert_eq!(light(0)["profile"]["kind"], "photometric");
    assert_eq!(light(1)["intensity"], json!({"lumens": 800.0}));
    assert_eq!(light(1)["profile"]["kind"], "photometric");
    // The journal holds what was acknowledged: its last word on light 0 is 5000 lm.
    let journal = std::fs::read_to_string(base.join("journal/edits.jsonl")).unwrap();
    let last_on_light_0 = journal
        .lines()
        .rev()
        .find(|l| l.contains("\"light\":0"))
        .unwrap();
    assert!(last_on_light_0.contains("5000"), "{last_on_light_0}");
    e.close().await;
    server.stop().await;
    std::fs::remove_dir_all(&base).unwrap();
}

/// Every HTTP error is a JSON body with a code (proto/README.md): unknown routes, wrong
/// methods, bodies over the limit, text that is not JSON (`bad_json`) apart from JSON of the
/// wrong shape (`bad_field`), probes past an address's rate (`rate_limited`). An id over 64 bytes is refused without being echoed (a reply
/// with it would break server.json, which the test client checks every message against).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn errors_are_json_and_long_ids_are_not_echoed() {
    let mut options = ServeOptions::new(demo::cornell(), "demo:cornell", settings());
    options.limits.max_probe_points = 10;
    let server = start(options).await.unwrap();
    let addr = server.addr;
    let json_error = |status: u16, body: &[u8]| -> Value {
        let v: Value = serde_json::from_slice(body).unwrap_or_else(|e| {
            panic!(
                "{status}: not JSON ({e}): {}",
                String::from_utf8_lossy(body)
            )
        });
        assert!(v["code"].is_string() && v["message"].is_string(), "{v}");
        v
    };
    let (status, headers, body) = http_get(addr, "/no/such/route").await;
    assert_eq!(status, 404);
    assert_eq!(header(&headers, "content-type"), Some("application/json"));
    assert_eq!(json_error(status, &body)["code"], "not_found");
    let (status, _, body) = http_request(addr, "POST", "/healthz", b"{}").await;
    assert_eq!(status, 405);
    assert_eq!(json_error(status, &body)["code"], "method_not_allowed");
    let big = vec![b' '; 9 << 20];
    let (status, _, body) = http_request(addr, "POST", "/probe", &big).await;
    assert_eq!(status, 413);
    assert_eq!(json_error(status, &body)["code"], "limit_exceeded");
    let (status, _, body) = http_request(addr, "POST", "/probe", b"{not json").await;
    assert_eq!(status, 400);
    assert_eq!(json_error(status, &body)["code"], "bad_json");
    let (status, _, body) = http_request(
        addr,
        "POST",
        "/probe",
        br#"{"points":[{"position":"here"}]}"#,
    )
    .await;
    assert_eq!(status, 400);
    let v = json_error(status, &body);
    assert_eq!(v["code"], "bad_field");
    assert!(
        v["message"]
            .as_str()
            .unwrap()
            .contains("points[0].position"),
        "{v}"
    );

    // An address may probe max_probe_points points a second, bursts of twice that.
    let ten: Vec<Value> = (0..10)
        .map(|_| json!({"position": [0, 0.5, 0], "normal": [0, 1, 0]}))
        .collect();
    let body = json!({"points": ten}).to_string();
    let mut statuses = Vec::new();
    for _ in 0..3 {
        let (status, _, reply) = http_request(addr, "POST", "/probe", body.as_bytes()).await;
        statuses.push(status);
        if status == 429 {
            assert_eq!(json_error(status, &reply)["code"], "rate_limited");
        }
    }
    assert_eq!(statuses, [200, 200, 429]);

    let mut c = Client::connect(addr).await;
    c.hello("viewer", None).await;
    let long = "x".repeat(100);
    c.send(json!({"type": "ping", "id": long})).await;
    let Incoming::Text(reply) = c.next().await else {
        panic!("no reply")
    };
    assert_eq!(reply["code"], "bad_field", "{reply}");
    assert_eq!(reply["field"], "id");
    assert!(reply.get("id").is_none_or(|i| i.is_null()), "{reply}");
    assert_eq!(
        c.request(json!({"type": "ping", "id": "after"})).await["type"],
        "pong"
    );
    c.close().await;
    server.stop().await;
}

/// Fifty sockets that trickle their request headers a byte at a time are closed at the header
/// deadline, while `/healthz` answers throughout; a websocket that never says hello is closed
/// (1008) at the hello deadline.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn slow_headers_and_silent_websockets_are_closed_on_time() {
    let server = quick_server().await;
    let addr = server.addr;
    let mut slow = Vec::new();
    for _ in 0..50 {
        let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
        s.write_all(b"GET /healthz HTTP/1.1\r\nHo").await.unwrap();
        slow.push(s);
    }
    let trickle = tokio::spawn(async move {
        let start = Instant::now();
        let mut open = slow;
        let mut closed_at = Vec::new();
        while !open.is_empty() && start.elapsed() < Duration::from_secs(10) {
            tokio::time::sleep(Duration::from_millis(100)).await;
            let mut still = Vec::new();
            for mut s in open {
                let mut probe = [0u8; 1024];
                // A byte of header, then see whether the server has hung up.
                let wrote = s.write_all(b"s").await.is_ok();
                let gone = match tokio::time::timeout(Duration::from_millis(1), s.read(&mut probe))
                    .await
                {
                    Ok(Ok(0)) | Ok(Err(_)) => true,
                    Ok(Ok(_)) => true,
                    Err(_) => !wrote,
                };
                if gone {
                    closed_at.push(start.elapsed().as_secs_f64());
                } else {
                    still.push(s);
                }
            }
            open = still;
        }
        (open.len(), closed_at)
    });
    for _ in 0..10 {
        let (status, _, _) = http_get(addr, "/healthz").await;
        assert_eq!(status, 200);
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let (left, closed_at) = trickle.await.unwrap();
    assert_eq!(left, 0, "slow sockets still open after 10 s");
    let last = closed_at.iter().cloned().fold(0.0, f64::max);
    assert!(
        last < 3.0,
        "the last slow socket closed after {last:.2} s (deadline 0.8 s)"
    );

    let (mut ws, _) = tokio_tungstenite::connect_async(format!("ws://{addr}/ws"))
        .await
        .unwrap();
    let start = Instant::now();
    let code = loop {
        match tokio::time::timeout(Duration::from_secs(5), ws.next()).await {
            Ok(Some(Ok(tokio_tungstenite::tungstenite::Message::Close(c)))) => {
                break c.map(|c| u16::from(c.code))
            }
            Ok(Some(Ok(_))) => continue,
            other => panic!("no close frame: {other:?}"),
        }
    };
    assert_eq!(code, Some(1008));
    assert!(
        start.elapsed() < Duration::from_secs(3),
        "{:?}",
        start.elapsed()
    );
    server.stop().await;
}

/// Connections over the per-address cap are closed unanswered (and counted); when the
/// others go, new ones are served again.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn connections_over_the_cap_are_refused_until_others_go() {
    let mut options = ServeOptions::new(demo::cornell(), "demo:cornell", settings());
    options.connections = ConnectionLimits {
        max_per_address: 4,
        ..quick_limits()
    };
    options.connections.header_timeout = Duration::from_secs(30);
    let server = start(options).await.unwrap();
    let addr = server.addr;
    let mut held = Vec::new();
    for _ in 0..4 {
        held.push(tokio::net::TcpStream::connect(addr).await.unwrap());
    }
    tokio::time::sleep(Duration::from_millis(200)).await;
    let mut over = tokio::net::TcpStream::connect(addr).await.unwrap();
    let _ = over
        .write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        .await;
    let t = closed_within(&mut over, Duration::from_secs(5)).await;
    assert!(
        t.is_some_and(|t| t < 1.0),
        "the fifth connection was not refused: {t:?}"
    );
    drop(held);
    tokio::time::sleep(Duration::from_millis(200)).await;
    let (status, _, _) = http_get(addr, "/healthz").await;
    assert_eq!(status, 200);
    let (_, _, metrics) = http_get(addr, "/metrics").await;
    let metrics = String::from_utf8_lossy(&metrics);
    let refused: u64 = metrics
        .lines()
        .find_map(|l| l.strip_prefix("kiln_connections_refused_total "))
        .and_then(|v| v.parse().ok())
        .unwrap();
    assert!(refused >= 1, "{metrics}");
    server.stop().await;
}

/// A client that sends requests and never reads their replies is disconnected once a reply
/// waits past the send deadline; the server goes on serving others.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_that_never_reads_is_disconnected() {
    let server = quick_server().await;
    let addr = server.addr;
    let (ws, _) = tokio_tungstenite::connect_async(format!("ws://{addr}/ws"))
        .await
        .unwrap();
    let (mut sink, mut stream) = ws.split();
    use tokio_tungstenite::tungstenite::Message;
    sink.send(Message::Text(
        r#"{"type":"hello","id":"h","protocol":[1],"role":"viewer"}"#.into(),
    ))
    .await
    .unwrap();
    // Scene replies (a few kB each) until the socket's buffers are full, never read.
    let start = Instant::now();
    let mut sent = 0;
    while start.elapsed() < Duration::from_secs(6) {
        let m = Message::Text(format!(r#"{{"type":"scene","id":{sent}}}"#).into());
        match tokio::time::timeout(Duration::from_millis(200), sink.send(m)).await {
            Ok(Ok(())) => sent += 1,
            Ok(Err(_)) => break,
            Err(_) => {}
        }
        if sent % 50 == 0 {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }
    // The server has given up on it: what it wrote drains, then the stream ends.
    let drained = tokio::time::timeout(Duration::from_secs(20), async {
        while let Some(Ok(_)) = stream.next().await {}
    })
    .await;
    assert!(
        drained.is_ok(),
        "still connected after {sent} unread requests"
    );
    let (status, _, _) = http_get(addr, "/healthz").await;
    assert_eq!(status, 200);
    server.stop().await;
}

/// Eight 30,000-point HTTP probes sent and abandoned, then an edit: the engine thread only
/// takes each probe's inputs, so the edit is applied as on an idle server, and the abandoned
/// evaluations stop (counted in `kiln_probes_cancelled_total`). The seconds are printed, not
/// asserted (tests assert no wall-clock times).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn abandoned_probes_do_not_hold_up_edits_and_stop() {
    let server = start(cornell()).await.unwrap();
    let addr = server.addr;
    wait_converged(addr).await;
    let mut e = Client::connect(addr).await;
    e.hello("editor", Some(&server.token)).await;
    let applied = |epoch: u64| async move {
        let t = Instant::now();
        loop {
            let h = health(addr).await;
            if h["epoch"].as_u64().unwrap() >= epoch {
                return t.elapsed().as_secs_f64();
            }
            assert!(t.elapsed() < DEADLINE, "edit {epoch} never applied: {h}");
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    };
    let edit = |x: f32, id: &str| {
        json!({"type": "edit", "id": id, "edit": {"edit": "move_object", "object": 6,
            "transform": {"translation": [x, 0.3, 0.35]}}})
    };
    let ack = e.request(edit(0.1, "idle")).await;
    let idle = applied(ack["epoch"].as_u64().unwrap()).await;
    wait_converged(addr).await;
    let points: Vec<Value> = (0..30_000)
        .map(|i| json!({"position": [(i % 100) as f32 * 0.01 - 0.5, 0.01, 0.0], "normal": [0, 1, 0]}))
        .collect();
    let body = json!({"points": points}).to_string();
    for _ in 0..8 {
        let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
        let head = format!(
            "POST /probe HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n",
            body.len()
        );
        s.write_all(head.as_bytes()).await.unwrap();
        s.write_all(body.as_bytes()).await.unwrap();
        drop(s);
    }
    tokio::time::sleep(Duration::from_millis(100)).await;
    let ack = e.request(edit(0.2, "loaded")).await;
    assert_eq!(ack["type"], "ack", "{ack}");
    let loaded = applied(ack["epoch"].as_u64().unwrap()).await;
    println!("edit applied {idle:.3} s after its ack on an idle server, {loaded:.3} s after 8 abandoned probes");
    let metric = |text: &str, name: &str| -> u64 {
        text.lines()
            .find_map(|l| l.strip_prefix(&format!("{name} ")))
            .and_then(|v| v.parse().ok())
            .unwrap()
    };
    let t = Instant::now();
    loop {
        let (_, _, m) = http_get(addr, "/metrics").await;
        let m = String::from_utf8_lossy(&m).to_string();
        if metric(&m, "kiln_probes_cancelled_total") >= 1 {
            break;
        }
        assert!(
            t.elapsed() < DEADLINE,
            "no abandoned probe was stopped: {m}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    e.close().await;
    server.stop().await;
}

/// The resident memory of this process (kB), from /proc.
fn rss_kb() -> Option<u64> {
    std::fs::read_to_string("/proc/self/status")
        .ok()?
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))?
        .trim()
        .trim_end_matches(" kB")
        .parse()
        .ok()
}

/// Six clients without the editors' token each start a 32 MB message before any hello: the
/// transport refuses it at its frame header (over `max_message_bytes_without_token`), so
/// the server's memory rises by far less than 100 MB; with the token on the upgrade, the
/// full limit applies.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn large_messages_need_the_token_on_the_upgrade() {
    let server = start(cornell()).await.unwrap();
    let addr = server.addr;
    wait_converged(addr).await;
    let upgrade = |token: Option<&str>| {
        let auth = token.map_or(String::new(), |t| format!("Authorization: Bearer {t}\r\n"));
        format!(
            "GET /ws HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n{auth}\r\n"
        )
    };
    async fn open(addr: std::net::SocketAddr, request: &str) -> tokio::net::TcpStream {
        let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
        s.write_all(request.as_bytes()).await.unwrap();
        let mut head = Vec::new();
        let mut b = [0u8; 1];
        while !head.ends_with(b"\r\n\r\n") {
            s.read_exact(&mut b).await.unwrap();
            head.push(b[0]);
        }
        assert!(
            head.starts_with(b"HTTP/1.1 101"),
            "{}",
            String::from_utf8_lossy(&head)
        );
        s
    }
    // A masked text frame header for `len` bytes (mask key 0: the payload goes as is).
    let frame_header = |len: u64| {
        let mut h = vec![0x81u8, 0x80 | 127];
        h.extend_from_slice(&len.to_be_bytes());
        h.extend_from_slice(&[0, 0, 0, 0]);
        h
    };
    let before = rss_kb();
    let zeros = vec![b' '; 64 << 10];
    let mut refused = 0;
    for _ in 0..6 {
        let mut s = open(addr, &upgrade(None)).await;
        s.write_all(&frame_header(32 << 20)).await.unwrap();
        let mut sent = 0usize;
        while sent < 32 << 20 {
            if s.write_all(&zeros).await.is_err() {
                break;
            }
            sent += zeros.len();
        }
        if closed_within(&mut s, Duration::from_secs(10))
            .await
            .is_some()
        {
            refused += 1;
        }
    }
    assert_eq!(
        refused, 6,
        "the server took a 32 MB message from a client without the token"
    );
    if let (Some(a), Some(b)) = (before, rss_kb()) {
        let rise = b.saturating_sub(a) / 1024;
        println!(
            "resident memory {} MB before, {} MB after six refused 32 MB messages",
            a / 1024,
            b / 1024
        );
        assert!(rise < 100, "memory rose by {rise} MB");
    }
    // With the token on the upgrade a 2 MB message is taken (here: a ping with a long
    // padding field, refused by the decoder, not the transport).
    let mut s = open(addr, &upgrade(Some(&server.token))).await;
    let body = format!(
        r#"{{"type":"ping","id":"p","pad":"{}"}}"#,
        " ".repeat(2 << 20)
    );
    s.write_all(&frame_header(body.len() as u64)).await.unwrap();
    s.write_all(body.as_bytes()).await.unwrap();
    let mut reply = vec![0u8; 4096];
    let n = tokio::time::timeout(Duration::from_secs(10), s.read(&mut reply))
        .await
        .expect("a reply")
        .unwrap();
    let text = String::from_utf8_lossy(&reply[..n]);
    assert!(text.contains("hello_required"), "{text}");
    server.stop().await;
}
