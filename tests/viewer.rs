//! The web viewer in a real headless Chromium, driven over the DevTools protocol: it connects,
//! rebuilds and paints the lightmap from the server's tiles, shows the converged state, and
//! with the editor token sends an edit whose new epoch comes back to it as deltas.
//!
//! Needs Chromium (`scripts/test.sh` installs Debian's `chromium`); without one the test says
//! so and passes, except under CI (`CI` set), where a missing browser is a failure.

mod server_support;

use futures_util::{SinkExt, StreamExt};
use kiln::scene::demo;
use kiln::server::{start, ServeOptions};
use serde_json::{json, Value};
use server_support::*;
use std::time::{Duration, Instant};
use tokio_tungstenite::tungstenite::Message;

fn chromium() -> Option<std::path::PathBuf> {
    if let Ok(p) = std::env::var("KILN_CHROMIUM") {
        return Some(p.into());
    }
    [
        "/usr/bin/chromium",
        "/usr/bin/chromium-browser",
        "/usr/bin/google-chrome",
    ]
    .iter()
    .map(std::path::PathBuf::from)
    .find(|p| p.exists())
}

struct DevTools {
    ws: tokio_tungstenite::WebSocketStream<
        tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>,
    >,
    next: u64,
}

impl DevTools {
    async fn call(&mut self, method: &str, params: Value) -> Value {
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
                .unwrap();
            if let Some(Ok(Message::Text(t))) = msg {
                let v: Value = serde_json::from_str(t.as_str()).unwrap();
                if v["id"] == id {
                    return v;
                }
            }
        }
    }

    /// Evaluates a JS expression that returns a JSON string; parses it.
    async fn eval(&mut self, expression: &str) -> Value {
        let r = self
            .call(
                "Runtime.evaluate",
                json!({"expression": expression, "returnByValue": true}),
            )
            .await;
        match r["result"]["result"]["value"].as_str() {
            Some(s) => serde_json::from_str(s).unwrap(),
            None => Value::Null,
        }
    }
}

const PROBE_PAGE: &str = r#"(() => {
  const c = document.querySelector('#pages canvas');
  let sum = 0;
  if (c) { const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
           for (let i = 0; i < d.length; i += 4) sum += d[i] + d[i + 1] + d[i + 2]; }
  return JSON.stringify({converged: document.getElementById('converged').textContent,
    epoch: document.getElementById('epoch').textContent, painted: sum,
    move: !document.getElementById('move').disabled && state.scene !== null,
    rate: document.getElementById('rate').textContent,
    log: document.getElementById('editlog').textContent});
})()"#;

async fn wait_for(dt: &mut DevTools, what: &str, ok: impl Fn(&Value) -> bool) -> Value {
    let start = Instant::now();
    loop {
        let v = dt.eval(PROBE_PAGE).await;
        if ok(&v) {
            return v;
        }
        assert!(
            start.elapsed() < DEADLINE,
            "viewer never showed {what}: {v}"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_viewer_paints_the_lightmap_and_edits_through_the_server() {
    let Some(browser) = chromium() else {
        assert!(
            std::env::var("CI").is_err(),
            "CI must have Chromium for the viewer test"
        );
        eprintln!("skipped: no Chromium (set KILN_CHROMIUM or install chromium)");
        return;
    };
    let server = start(ServeOptions::new(
        demo::cornell(),
        "demo:cornell",
        settings(),
    ))
    .await
    .unwrap();
    let profile = std::env::temp_dir().join(format!("kiln-viewer-test-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&profile);
    let mut child = std::process::Command::new(browser)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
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
    let start_at = Instant::now();
    let port: u16 = loop {
        if let Ok(t) = std::fs::read_to_string(profile.join("DevToolsActivePort")) {
            if let Some(p) = t.lines().next().and_then(|l| l.parse().ok()) {
                break p;
            }
        }
        assert!(start_at.elapsed() < DEADLINE, "Chromium did not start");
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    let devtools: std::net::SocketAddr = ([127, 0, 0, 1], port).into();
    let (_, _, body) = http_get(devtools, "/json/list").await;
    let targets: Value = serde_json::from_slice(&body).unwrap();
    let page = targets
        .as_array()
        .unwrap()
        .iter()
        .find(|t| t["type"] == "page")
        .expect("a page target");
    let (ws, _) = tokio_tungstenite::connect_async(page["webSocketDebuggerUrl"].as_str().unwrap())
        .await
        .unwrap();
    let mut dt = DevTools { ws, next: 0 };
    let url = format!("http://{}/?token={}", server.addr, server.token);
    dt.call("Page.navigate", json!({"url": url})).await;

    let v = wait_for(&mut dt, "a painted, converged lightmap", |v| {
        v["converged"] == "yes" && v["painted"].as_f64() > Some(0.0) && v["move"] == true
    })
    .await;
    assert_eq!(v["epoch"], "0");
    dt.eval("(() => { document.getElementById('move').click(); return '1'; })()")
        .await;
    let v = wait_for(&mut dt, "the edit's epoch, converged", |v| {
        v["epoch"] == "1" && v["converged"] == "yes"
    })
    .await;
    assert!(
        v["log"].as_str().unwrap().contains("accepted: epoch 1"),
        "{v}"
    );
    // The states of the edit arrived a moment ago: the rate readout counts them.
    let rate: f64 = v["rate"].as_str().unwrap().parse().unwrap();
    assert!(rate > 0.0, "{v}");
    // Opened with ?token=, the token field shows it.
    let shown = dt
        .eval("JSON.stringify(document.getElementById('token').value)")
        .await;
    assert_eq!(shown, json!(server.token));
    // Dim, then brighten after a refreshed scene: the light comes back to its lumens (the
    // refreshed scene already carries the dimmed value).
    let lumens = |scene: &Value| scene["lights"][0]["light"]["intensity"]["lumens"].as_f64();
    let before = {
        let mut c = Client::connect(server.addr).await;
        c.hello("viewer", None).await;
        lumens(&c.request(json!({"type": "scene", "id": "s"})).await)
    };
    for (epoch, click) in [("2", "dim"), ("3", "move"), ("4", "dim")] {
        dt.eval(&format!(
            "(() => {{ document.getElementById('{click}').click(); return '1'; }})()"
        ))
        .await;
        wait_for(&mut dt, "the edit's epoch, converged", |v| {
            v["epoch"] == epoch && v["converged"] == "yes"
        })
        .await;
    }
    let mut c = Client::connect(server.addr).await;
    c.hello("viewer", None).await;
    let after = lumens(&c.request(json!({"type": "scene", "id": "s"})).await);
    assert!(before.is_some());
    assert_eq!(after, before, "dim then brighten restores the light");
    let h = health(server.addr).await;
    assert_eq!(h["epoch"], 4);
    child.kill().unwrap();
    child.wait().unwrap();
    server.stop().await;
    let _ = std::fs::remove_dir_all(&profile);
}
