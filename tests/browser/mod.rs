//! A real headless Chromium driven over the DevTools protocol: navigate, evaluate, send mouse
//! and key input as a user would, take screenshots. Tests of the web viewer use it.
//!
//! Needs Chromium (`scripts/test.sh` installs Debian's `chromium`; `KILN_CHROMIUM` names
//! another); [`Browser::launch`] returns None without one, and tests then say so and pass,
//! except under CI (`CI` set), where a missing browser is a failure.

use futures_util::{SinkExt, StreamExt};
use serde_json::{json, Value};
use std::path::PathBuf;
use std::time::{Duration, Instant};
use tokio_tungstenite::tungstenite::Message;

pub const DEADLINE: Duration = Duration::from_secs(180);
/// The page's size in CSS pixels (and screenshot pixels: the scale factor is 1).
pub const VIEWPORT: (u32, u32) = (1280, 800);

fn chromium() -> Option<PathBuf> {
    if let Ok(p) = std::env::var("KILN_CHROMIUM") {
        return Some(p.into());
    }
    [
        "/usr/bin/chromium",
        "/usr/bin/chromium-browser",
        "/usr/bin/google-chrome",
    ]
    .iter()
    .map(PathBuf::from)
    .find(|p| p.exists())
}

type Socket =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

pub struct Browser {
    child: std::process::Child,
    profile: PathBuf,
    ws: Socket,
    next: u64,
    /// Exceptions and console errors the page reported, in order.
    pub errors: Vec<String>,
}

impl Browser {
    /// Starts Chromium on a blank page, or None where there is none (a failure under CI).
    pub async fn launch(name: &str) -> Option<Browser> {
        let Some(path) = chromium() else {
            assert!(
                std::env::var("CI").is_err(),
                "CI must have Chromium for the viewer tests"
            );
            eprintln!("skipped: no Chromium (set KILN_CHROMIUM or install chromium)");
            return None;
        };
        let profile = std::env::temp_dir().join(format!("kiln-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&profile);
        let child = std::process::Command::new(path)
            .args([
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                // WebGL on the CPU (SwiftShader): these machines have no GPU.
                "--enable-unsafe-swiftshader",
                "--disable-quic",
                "--no-first-run",
                "--disable-background-networking",
                "--disable-background-timer-throttling",
                "--disable-renderer-backgrounding",
                "--disable-component-update",
                "--disable-sync",
                "--remote-debugging-port=0",
                "about:blank",
            ])
            .arg(format!("--user-data-dir={}", profile.display()))
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        // Chromium writes the port it chose into the profile.
        let start = Instant::now();
        let port: u16 = loop {
            if let Ok(t) = std::fs::read_to_string(profile.join("DevToolsActivePort")) {
                if let Some(p) = t.lines().next().and_then(|l| l.parse().ok()) {
                    break p;
                }
            }
            assert!(start.elapsed() < DEADLINE, "Chromium did not start");
            tokio::time::sleep(Duration::from_millis(100)).await;
        };
        let devtools: std::net::SocketAddr = ([127, 0, 0, 1], port).into();
        let (_, _, body) = super::server_support::http_get(devtools, "/json/list").await;
        let targets: Value = serde_json::from_slice(&body).unwrap();
        let page = targets
            .as_array()
            .unwrap()
            .iter()
            .find(|t| t["type"] == "page")
            .expect("a page target")
            .clone();
        let (ws, _) =
            tokio_tungstenite::connect_async(page["webSocketDebuggerUrl"].as_str().unwrap())
                .await
                .unwrap();
        let mut b = Browser {
            child,
            profile,
            ws,
            next: 0,
            errors: Vec::new(),
        };
        b.call("Runtime.enable", json!({})).await;
        b.call(
            "Emulation.setDeviceMetricsOverride",
            json!({"width": VIEWPORT.0, "height": VIEWPORT.1, "deviceScaleFactor": 1, "mobile": false}),
        )
        .await;
        Some(b)
    }

    /// One DevTools call; events that arrive meanwhile are kept where they report errors.
    pub async fn call(&mut self, method: &str, params: Value) -> Value {
        self.next += 1;
        let id = self.next;
        let m = json!({"id": id, "method": method, "params": params});
        self.ws
            .send(Message::Text(m.to_string().into()))
            .await
            .unwrap();
        loop {
            let msg = tokio::time::timeout(DEADLINE, self.ws.next())
                .await
                .expect("DevTools did not answer");
            let Some(Ok(Message::Text(t))) = msg else {
                continue;
            };
            let v: Value = serde_json::from_str(t.as_str()).unwrap();
            if v["id"] == id {
                return v;
            }
            match v["method"].as_str() {
                Some("Runtime.exceptionThrown") => self
                    .errors
                    .push(v["params"]["exceptionDetails"].to_string()),
                Some("Runtime.consoleAPICalled") if v["params"]["type"] == "error" => {
                    self.errors.push(v["params"]["args"].to_string())
                }
                _ => {}
            }
        }
    }

    pub async fn navigate(&mut self, url: &str) {
        self.call("Page.navigate", json!({"url": url})).await;
    }

    /// Evaluates a JS expression (awaiting a promise) and returns its value.
    pub async fn eval(&mut self, expression: &str) -> Value {
        let r = self
            .call(
                "Runtime.evaluate",
                json!({"expression": expression, "returnByValue": true, "awaitPromise": true}),
            )
            .await;
        if let Some(e) = r["result"]["exceptionDetails"].as_object() {
            panic!("page script failed: {expression}: {e:?}");
        }
        r["result"]["result"]["value"].clone()
    }

    /// Evaluates an expression that returns a JSON string; parses it (Null before it can).
    pub async fn eval_json(&mut self, expression: &str) -> Value {
        match self.eval(expression).await.as_str() {
            Some(s) => serde_json::from_str(s).unwrap(),
            None => Value::Null,
        }
    }

    /// Polls `expression` (a JSON string) until `ok` holds; panics past the deadline.
    pub async fn wait_for(
        &mut self,
        what: &str,
        expression: &str,
        ok: impl Fn(&Value) -> bool,
    ) -> Value {
        let start = Instant::now();
        loop {
            let v = self.eval_json(expression).await;
            if ok(&v) {
                return v;
            }
            assert!(
                start.elapsed() < DEADLINE,
                "the page never showed {what}: {v}\npage errors: {:?}",
                self.errors
            );
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }

    async fn mouse(&mut self, kind: &str, x: f64, y: f64, buttons: u32) {
        self.call(
            "Input.dispatchMouseEvent",
            json!({"type": kind, "x": x, "y": y, "button": "left", "buttons": buttons, "clickCount": 1}),
        )
        .await;
    }

    /// A left click at page pixel (x, y), pointer moved there first.
    pub async fn click(&mut self, x: f64, y: f64) {
        self.mouse("mouseMoved", x, y, 0).await;
        self.mouse("mousePressed", x, y, 1).await;
        self.mouse("mouseReleased", x, y, 0).await;
    }

    /// Presses at `from`, moves to `to` in `steps` moves (pausing between them, as a hand
    /// would), releases there.
    pub async fn drag(&mut self, from: (f64, f64), to: (f64, f64), steps: u32) {
        self.mouse("mouseMoved", from.0, from.1, 0).await;
        self.mouse("mousePressed", from.0, from.1, 1).await;
        for i in 1..=steps {
            let t = i as f64 / steps as f64;
            let (x, y) = (from.0 + (to.0 - from.0) * t, from.1 + (to.1 - from.1) * t);
            self.mouse("mouseMoved", x, y, 1).await;
            tokio::time::sleep(Duration::from_millis(25)).await;
        }
        self.mouse("mouseReleased", to.0, to.1, 0).await;
    }

    pub async fn key(&mut self, key: &str) {
        for kind in ["keyDown", "keyUp"] {
            self.call("Input.dispatchKeyEvent", json!({"type": kind, "key": key}))
                .await;
        }
    }

    /// The page as the user sees it.
    pub async fn screenshot(&mut self) -> image::RgbaImage {
        let r = self
            .call("Page.captureScreenshot", json!({"format": "png"}))
            .await;
        let png = base64_decode(r["result"]["data"].as_str().expect("screenshot data"));
        image::load_from_memory_with_format(&png, image::ImageFormat::Png)
            .unwrap()
            .to_rgba8()
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        let _ = std::fs::remove_dir_all(&self.profile);
    }
}

/// Standard base64 (the DevTools protocol's encoding of binary results).
fn base64_decode(s: &str) -> Vec<u8> {
    let value = |c: u8| match c {
        b'A'..=b'Z' => c - b'A',
        b'a'..=b'z' => c - b'a' + 26,
        b'0'..=b'9' => c - b'0' + 52,
        b'+' => 62,
        b'/' => 63,
        _ => panic!("not base64: {c}"),
    };
    let bytes: Vec<u8> = s.bytes().filter(|&c| c != b'=').collect();
    let mut out = Vec::with_capacity(bytes.len() * 3 / 4);
    for chunk in bytes.chunks(4) {
        let v: Vec<u32> = chunk.iter().map(|&c| value(c) as u32).collect();
        let n = v.iter().fold(0u32, |acc, &x| acc << 6 | x) << (6 * (4 - v.len()));
        for k in 0..v.len() - 1 {
            out.push((n >> (16 - 8 * k)) as u8);
        }
    }
    out
}

/// Linear luminance of an sRGB screenshot pixel, averaged over a (2r+1)² box.
pub fn pixel_luminance(img: &image::RgbaImage, x: f64, y: f64, r: i64) -> f64 {
    let lin = |c: u8| {
        let c = c as f64 / 255.0;
        if c <= 0.04045 {
            c / 12.92
        } else {
            ((c + 0.055) / 1.055).powf(2.4)
        }
    };
    let mut sum = 0.0;
    let mut n = 0.0f64;
    for dy in -r..=r {
        for dx in -r..=r {
            let (px, py) = (x.round() as i64 + dx, y.round() as i64 + dy);
            if px < 0 || py < 0 || px >= img.width() as i64 || py >= img.height() as i64 {
                continue;
            }
            let p = img.get_pixel(px as u32, py as u32);
            sum += 0.2126 * lin(p[0]) + 0.7152 * lin(p[1]) + 0.0722 * lin(p[2]);
            n += 1.0;
        }
    }
    sum / n.max(1.0)
}

#[test]
fn base64_decodes_what_it_should() {
    assert_eq!(base64_decode("aGVsbG8="), b"hello");
    assert_eq!(base64_decode("aGVsbG8h"), b"hello!");
    assert_eq!(base64_decode("aGk="), b"hi");
}
