//! A real websocket client of the kiln protocol for the server tests (tokio-tungstenite),
//! with every server text message checked against `proto/schema/server.json`, a mirror that
//! rebuilds the lightmap from snapshot + deltas and detects gaps, and a minimal HTTP GET.
#![allow(dead_code)]

use futures_util::{SinkExt, StreamExt};
use kiln::server::frame;
use kiln::settings::BakeSettings;
use serde_json::{json, Value};
use std::net::SocketAddr;
use std::sync::OnceLock;
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio_tungstenite::tungstenite::Message;

pub mod nats;

/// Small bake settings: a debug-build cornell box converges in seconds.
pub fn settings() -> BakeSettings {
    let mut s = BakeSettings::default();
    s.atlas.texels_per_metre = 4.0;
    s.paths.paths = 2_000;
    s.clusters.budget = 48;
    s.accumulate.shadow_samples = 1;
    s
}

fn schema_dir() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("proto/schema")
}

fn load(name: &str) -> Value {
    serde_json::from_str(&std::fs::read_to_string(schema_dir().join(name)).unwrap()).unwrap()
}

/// A validator for one of the protocol's schemas (`client.json`, `server.json`).
pub fn validator(name: &str) -> jsonschema::Validator {
    let common = jsonschema::Resource::from_contents(load("common.json")).unwrap();
    jsonschema::options()
        .with_resource("https://kiln.invalid/proto/common.json", common)
        .build(&load(name))
        .unwrap()
}

pub fn server_schema() -> &'static jsonschema::Validator {
    static V: OnceLock<jsonschema::Validator> = OnceLock::new();
    V.get_or_init(|| validator("server.json"))
}

pub fn assert_valid(v: &jsonschema::Validator, message: &Value) {
    let errors: Vec<String> = v
        .iter_errors(message)
        .map(|e| format!("{} at {}", e, e.instance_path))
        .collect();
    assert!(errors.is_empty(), "{message} breaks the schema: {errors:?}");
}

/// What came in.
#[derive(Debug)]
pub enum Incoming {
    Text(Value),
    Binary(Vec<u8>),
    Closed(Option<u16>),
}

type Ws =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

pub struct Client {
    ws: Ws,
    pub mirror: Mirror,
    /// Text messages read while waiting for something else.
    pub seen: Vec<Value>,
}

pub const DEADLINE: Duration = Duration::from_secs(120);

impl Client {
    pub async fn connect(addr: SocketAddr) -> Client {
        let (ws, _) = tokio_tungstenite::connect_async(format!("ws://{addr}/ws"))
            .await
            .expect("websocket connects");
        Client {
            ws,
            mirror: Mirror::default(),
            seen: Vec::new(),
        }
    }

    pub async fn send(&mut self, v: Value) {
        self.send_text(&v.to_string()).await;
    }

    pub async fn send_text(&mut self, s: &str) {
        self.ws.send(Message::Text(s.into())).await.unwrap();
    }

    pub async fn send_binary(&mut self, b: Vec<u8>) {
        self.ws.send(Message::Binary(b.into())).await.unwrap();
    }

    /// The next message; text is schema-checked and binary frames go to the mirror too.
    pub async fn next(&mut self) -> Incoming {
        loop {
            let m = tokio::time::timeout(DEADLINE, self.ws.next())
                .await
                .expect("a message within the deadline");
            return match m {
                Some(Ok(Message::Text(t))) => {
                    let v: Value = serde_json::from_str(t.as_str()).unwrap();
                    assert_valid(server_schema(), &v);
                    Incoming::Text(v)
                }
                Some(Ok(Message::Binary(b))) => Incoming::Binary(b.to_vec()),
                Some(Ok(Message::Close(c))) => Incoming::Closed(c.map(|c| c.code.into())),
                Some(Ok(_)) => continue,
                Some(Err(_)) | None => Incoming::Closed(None),
            };
        }
    }

    /// Sends a message and returns the reply carrying its id; deltas that arrive meanwhile
    /// go to the mirror.
    pub async fn request(&mut self, v: Value) -> Value {
        let id = v["id"].clone();
        assert!(!id.is_null(), "requests carry an id");
        self.send(v).await;
        loop {
            match self.next().await {
                Incoming::Text(m) => {
                    if m["id"] == id {
                        return m;
                    }
                    self.feed_text(m).await;
                }
                Incoming::Binary(b) => self.mirror.frame(&b),
                Incoming::Closed(c) => panic!("closed ({c:?}) while waiting for {id}"),
            }
        }
    }

    async fn feed_text(&mut self, m: Value) {
        if self.mirror.text(&m) == Some(Action::Resync) {
            self.send(json!({"type": "resync", "id": "resync"})).await;
        }
        self.seen.push(m);
    }

    pub async fn hello(&mut self, role: &str, token: Option<&str>) -> Value {
        let mut m = json!({"type": "hello", "id": "hello", "protocol": [1], "role": role});
        if let Some(t) = token {
            m["token"] = json!(t);
        }
        let reply = self.request(m).await;
        if reply["type"] == "welcome" {
            self.mirror.shape(&reply);
        }
        reply
    }

    /// Subscribes and reads the snapshot; returns the `subscribed` reply (or the error).
    pub async fn subscribe(&mut self, v: Value) -> Value {
        let r = self.request(v).await;
        if r["type"] == "subscribed" {
            self.mirror.at = None;
            self.pump_until(|m| m.at.is_some()).await;
        }
        r
    }

    /// Reads until the mirror is whole at state `seq` or later and `done` holds.
    pub async fn pump_until(&mut self, mut done: impl FnMut(&Mirror) -> bool) {
        let start = Instant::now();
        while !done(&self.mirror) {
            assert!(start.elapsed() < DEADLINE, "pump_until timed out");
            match self.next().await {
                Incoming::Text(m) => self.feed_text(m).await,
                Incoming::Binary(b) => self.mirror.frame(&b),
                Incoming::Closed(c) => panic!("closed ({c:?}) while pumping"),
            }
        }
    }

    pub async fn close(mut self) {
        let _ = self.ws.close(None).await;
    }
}

#[derive(Debug, PartialEq, Eq)]
pub enum Action {
    Resync,
}

/// The lightmap as a subscriber rebuilds it.
#[derive(Default)]
pub struct Mirror {
    /// Per page: width, height, texels.
    pub pages: Vec<(u32, u32, Vec<[f32; 3]>)>,
    /// The whole state the mirror holds; None before a snapshot or after a gap.
    pub at: Option<u64>,
    pub estimate: Value,
    frames_since: u64,
    pub gaps: u64,
    pub snapshots: u64,
    pub updates: u64,
    pub frames: u64,
    pub frame_bytes: u64,
    /// Binary messages (several frames each with `batch_bytes`).
    pub messages: u64,
    /// Drop this many of the next delta frames (to make a gap on purpose).
    pub drop_frames: u64,
    pub last_seq_seen: u64,
}

impl Mirror {
    fn shape(&mut self, welcome: &Value) {
        self.pages = welcome["pages"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| {
                let (w, h) = (
                    p["width"].as_u64().unwrap() as u32,
                    p["height"].as_u64().unwrap() as u32,
                );
                (w, h, vec![[0.0; 3]; (w * h) as usize])
            })
            .collect();
    }

    /// Applies a binary message: one frame, or (`batch_bytes`) several back to back.
    pub fn frame(&mut self, mut bytes: &[u8]) {
        self.messages += 1;
        while !bytes.is_empty() {
            assert!(bytes.len() >= frame::HEADER_BYTES, "a cut frame");
            let len = u32::from_le_bytes(bytes[36..40].try_into().unwrap()) as usize;
            let (one, rest) = bytes.split_at(frame::HEADER_BYTES + len);
            self.one_frame(one);
            bytes = rest;
        }
    }

    fn one_frame(&mut self, bytes: &[u8]) {
        let (h, texels) = frame::decode(bytes).expect("the server's frames decode");
        self.frames += 1;
        self.frame_bytes += bytes.len() as u64;
        self.last_seq_seen = h.seq;
        if h.flags & frame::FLAG_SNAPSHOT == 0 && self.drop_frames > 0 {
            self.drop_frames -= 1;
            return;
        }
        let (w, _, page) = &mut self.pages[h.page as usize];
        let (x0, y0) = (
            h.tile_x as u32 * h.tile_size as u32,
            h.tile_y as u32 * h.tile_size as u32,
        );
        for row in 0..h.height as u32 {
            for col in 0..h.width as u32 {
                page[((y0 + row) * *w + x0 + col) as usize] =
                    texels[(row * h.width as u32 + col) as usize];
            }
        }
        self.frames_since += 1;
    }

    fn text(&mut self, m: &Value) -> Option<Action> {
        if m["type"] == "pages" {
            // The pages changed (added, or a new scene): those of the same size keep their
            // texels, the rest start empty.
            let told: Vec<(u32, u32)> = m["pages"]
                .as_array()
                .unwrap()
                .iter()
                .map(|p| {
                    (
                        p["width"].as_u64().unwrap() as u32,
                        p["height"].as_u64().unwrap() as u32,
                    )
                })
                .collect();
            self.pages.truncate(told.len());
            for (i, &(w, h)) in told.iter().enumerate() {
                let fresh = (w, h, vec![[0.0; 3]; (w * h) as usize]);
                match self.pages.get_mut(i) {
                    Some(p) if (p.0, p.1) == (w, h) => {}
                    Some(p) => *p = fresh,
                    None => self.pages.push(fresh),
                }
            }
            return None;
        }
        let frames = m["frames"].as_u64();
        let seq = m["seq"].as_u64();
        let action = match m["type"].as_str() {
            Some("snapshot") => {
                self.snapshots += 1;
                if frames == Some(self.frames_since) {
                    self.at = seq;
                    None
                } else {
                    self.gaps += 1;
                    self.at = None;
                    Some(Action::Resync)
                }
            }
            Some("update") => {
                self.updates += 1;
                if self.at.is_some()
                    && m["base"].as_u64() == self.at
                    && frames == Some(self.frames_since)
                {
                    self.at = seq;
                    None
                } else {
                    if self.at.is_some() {
                        self.gaps += 1;
                    }
                    self.at = None;
                    Some(Action::Resync)
                }
            }
            _ => return None,
        };
        self.frames_since = 0;
        self.estimate = m["estimate"].clone();
        action
    }

    pub fn converged(&self) -> bool {
        self.at.is_some() && self.estimate["converged"] == json!(true)
    }
}

/// `GET path` over plain HTTP/1.1: status, headers (lower-case names), body.
pub async fn http_get(addr: SocketAddr, path: &str) -> (u16, Vec<(String, String)>, Vec<u8>) {
    http_request(addr, "GET", path, &[]).await
}

pub async fn http_request(
    addr: SocketAddr,
    method: &str,
    path: &str,
    body: &[u8],
) -> (u16, Vec<(String, String)>, Vec<u8>) {
    http_request_with(addr, method, path, &[], body).await
}

/// An HTTP/1.1 request with extra headers (`Authorization`, …): status, headers, body.
pub async fn http_request_with(
    addr: SocketAddr,
    method: &str,
    path: &str,
    headers: &[(&str, &str)],
    body: &[u8],
) -> (u16, Vec<(String, String)>, Vec<u8>) {
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    let extra: String = headers
        .iter()
        .map(|(k, v)| format!("{k}: {v}\r\n"))
        .collect();
    let head = format!(
        "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\nContent-Type: application/json\r\n{extra}Content-Length: {}\r\n\r\n",
        body.len()
    );
    s.write_all(head.as_bytes()).await.unwrap();
    // A server may answer a body it refuses (413 on its declared length) before reading it,
    // and close: the rest of the body then meets a closed socket, and the answer is still
    // there to read.
    if let Err(e) = s.write_all(body).await {
        assert!(
            matches!(
                e.kind(),
                std::io::ErrorKind::BrokenPipe | std::io::ErrorKind::ConnectionReset
            ),
            "sending the body: {e}"
        );
    }
    // Read the head, then Content-Length bytes (some servers keep the connection open), or
    // to the end of the stream.
    let mut raw = Vec::new();
    let mut buf = [0u8; 16384];
    let deadline = Instant::now() + DEADLINE;
    let split = loop {
        if let Some(p) = raw.windows(4).position(|w| w == b"\r\n\r\n") {
            break p;
        }
        let n = tokio::time::timeout_at(deadline.into(), s.read(&mut buf))
            .await
            .unwrap()
            .unwrap();
        assert!(n > 0, "connection closed before the response head");
        raw.extend_from_slice(&buf[..n]);
    };
    let head = String::from_utf8_lossy(&raw[..split]).to_string();
    let mut lines = head.lines();
    let status: u16 = lines
        .next()
        .unwrap()
        .split(' ')
        .nth(1)
        .unwrap()
        .parse()
        .unwrap();
    let headers: Vec<(String, String)> = lines
        .filter_map(|l| l.split_once(':'))
        .map(|(k, v)| (k.trim().to_ascii_lowercase(), v.trim().to_string()))
        .collect();
    let length = header(&headers, "content-length").and_then(|v| v.parse::<usize>().ok());
    loop {
        if length.is_some_and(|n| raw.len() >= split + 4 + n) {
            break;
        }
        let n = tokio::time::timeout_at(deadline.into(), s.read(&mut buf))
            .await
            .unwrap()
            .unwrap();
        if n == 0 {
            break;
        }
        raw.extend_from_slice(&buf[..n]);
    }
    let mut body = raw[split + 4..].to_vec();
    if let Some(n) = length {
        body.truncate(n);
    }
    if headers
        .iter()
        .any(|(k, v)| k == "transfer-encoding" && v == "chunked")
    {
        body = dechunk(&body);
    }
    (status, headers, body)
}

fn dechunk(mut b: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    loop {
        let end = b.windows(2).position(|w| w == b"\r\n").unwrap();
        let n = usize::from_str_radix(std::str::from_utf8(&b[..end]).unwrap().trim(), 16).unwrap();
        if n == 0 {
            return out;
        }
        out.extend_from_slice(&b[end + 2..end + 2 + n]);
        b = &b[end + 2 + n + 2..];
    }
}

pub fn header<'a>(headers: &'a [(String, String)], name: &str) -> Option<&'a str> {
    headers
        .iter()
        .find(|(k, _)| k == name)
        .map(|(_, v)| v.as_str())
}

/// The server's page `page` as its EXR endpoint serves it, read back with the exr crate;
/// with the publication number it is at.
pub async fn server_page(addr: SocketAddr, page: usize) -> (u64, Vec<[f32; 3]>) {
    let (status, headers, body) = http_get(addr, &format!("/lightmap/{page}.exr")).await;
    assert_eq!(status, 200);
    let seq = header(&headers, "x-kiln-seq").unwrap().parse().unwrap();
    let path = std::env::temp_dir().join(format!(
        "kiln-test-page-{}-{}-{page}.exr",
        std::process::id(),
        addr.port()
    ));
    std::fs::write(&path, &body).unwrap();
    let (_, _, values) = kiln::lightmap::export::read_exr(&path).unwrap();
    std::fs::remove_file(&path).unwrap();
    (seq, values)
}

/// Starts `kiln serve` (the real binary) with `args` after `serve`, stdout piped and stderr
/// to `stderr`; returns it with the address from the line it prints once listening.
pub fn spawn_serve(
    args: &[&std::ffi::OsStr],
    stderr: std::process::Stdio,
) -> (std::process::Child, SocketAddr) {
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_kiln"))
        .arg("serve")
        .args(["--listen", "127.0.0.1:0"])
        .args(args)
        .stdout(std::process::Stdio::piped())
        .stderr(stderr)
        .spawn()
        .unwrap();
    let addr = listening_address(&mut child);
    (child, addr)
}

/// The address in the `listening on http://ADDR` line a kiln process prints first on its
/// (piped) stdout.
pub fn listening_address(child: &mut std::process::Child) -> SocketAddr {
    use std::io::BufRead;
    let mut line = String::new();
    std::io::BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    line.trim()
        .strip_prefix("listening on http://")
        .unwrap_or_else(|| panic!("unexpected first line {line:?}"))
        .parse()
        .unwrap()
}

/// `kiln serve` flags for a small, quick bake of demo `demo` at `density` texels/m.
pub fn small_bake<'a>(demo: &'a str, density: &'a str) -> Vec<&'a str> {
    vec![
        "--demo",
        demo,
        "--device",
        "cpu",
        "--paths",
        "2000",
        "--budget",
        "48",
        "--texel-density",
        density,
    ]
}

/// A crash test's session on the server at `addr`: edits 0..4 acknowledged one by one (each
/// journaled, `journal_length` counting them), 4..8 sent without waiting, then the server
/// SIGKILLed before their acks are read. Returns the acknowledged count.
pub async fn acknowledged_then_killed(
    addr: SocketAddr,
    token: &str,
    server: &mut std::process::Child,
) -> u64 {
    let mut editor = Client::connect(addr).await;
    assert_eq!(editor.hello("editor", Some(token)).await["type"], "welcome");
    for i in 0..4 {
        let r = editor.request(session_edit(i)).await;
        assert_eq!(r["type"], "ack", "{r}");
        assert_eq!(r["journal_length"], i + 1);
    }
    for i in 4..8 {
        editor.send(session_edit(i)).await;
    }
    server.kill().unwrap();
    server.wait().unwrap();
    4
}

/// Edit `i` of a crash test's session: an object added (it gets id 7), then moves of the
/// short box by name.
pub fn session_edit(i: usize) -> Value {
    if i == 0 {
        return json!({"type": "edit", "id": i, "edit": {"edit": "add_object",
            "name": "added_box", "mesh": "short_box", "materials": ["white"],
            "transform": {"translation": [-0.5, 0.3, 0.6], "scale": [0.5, 0.5, 0.5]}}});
    }
    let x = -0.3 + 0.05 * i as f32;
    json!({"type": "edit", "id": i, "edit": {"edit": "move_object", "object": "short_box",
        "transform": {"translation": [x, 0.3, 0.35]}}})
}

/// The bits of a page's values, to compare lightmaps exactly.
pub fn bits(v: &[[f32; 3]]) -> Vec<u32> {
    v.iter().flatten().map(|x| x.to_bits()).collect()
}

/// `/healthz` as JSON (and it must answer 200: a healthy server).
pub async fn health(addr: SocketAddr) -> Value {
    let (status, _, body) = http_get(addr, "/healthz").await;
    assert_eq!(status, 200);
    serde_json::from_slice(&body).unwrap()
}

/// Waits until the server reports a converged lightmap; returns its health.
pub async fn wait_converged(addr: SocketAddr) -> Value {
    let start = Instant::now();
    loop {
        let h = health(addr).await;
        if h["converged"] == json!(true) {
            return h;
        }
        assert!(start.elapsed() < DEADLINE, "server did not converge: {h}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}
