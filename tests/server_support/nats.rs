//! A real `nats-server -js` for the tests and benchmarks of the journal in NATS and the
//! sharded bake (Debian's package; `scripts/test.sh` installs it).

use super::{listening_address, DEADLINE};
use serde_json::json;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Stdio};
use std::time::{Duration, Instant};

/// The installed `nats-server`, if there is one.
pub fn nats_server() -> Option<PathBuf> {
    ["/usr/sbin/nats-server", "/usr/bin/nats-server"]
        .iter()
        .map(PathBuf::from)
        .find(|p| p.exists())
}

/// `nats-server -js` on a free loopback port, storing in `dir`; killed on drop.
pub struct Nats {
    child: Child,
    pub url: String,
}

impl Drop for Nats {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

pub async fn start_nats(bin: &Path, dir: &Path) -> Nats {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let child = std::process::Command::new(bin)
        .args(["-js", "-a", "127.0.0.1", "-p", &port.to_string(), "-sd"])
        .arg(dir)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let start = Instant::now();
    while tokio::net::TcpStream::connect(("127.0.0.1", port))
        .await
        .is_err()
    {
        assert!(start.elapsed() < DEADLINE, "nats-server did not start");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    Nats {
        child,
        url: format!("nats://127.0.0.1:{port}"),
    }
}

/// The `kiln worker` command on log `key` with `args` (its shard or shards), its stderr to
/// `log`.
pub fn worker_command(nats: &str, key: &str, args: &[&str], log: &Path) -> std::process::Command {
    let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_kiln"));
    c.args([
        "worker",
        "--nats",
        nats,
        "--nats-log",
        key,
        "--device",
        "cpu",
    ])
    .args(args)
    .stderr(Stdio::from(std::fs::File::create(log).unwrap()));
    c
}

pub fn spawn_worker(nats: &str, key: &str, args: &[&str], log: &Path) -> Child {
    worker_command(nats, key, args, log)
        .stdout(Stdio::null())
        .spawn()
        .unwrap()
}

/// A worker serving `/healthz` and `/metrics`, with the address it printed.
pub fn spawn_listening_worker(
    nats: &str,
    key: &str,
    args: &[&str],
    log: &Path,
) -> (Child, SocketAddr) {
    let mut child = worker_command(nats, key, args, log)
        .args(["--listen", "127.0.0.1:0"])
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let addr = listening_address(&mut child);
    (child, addr)
}

/// The edits the sharded tests and the sharding bench send: a move, a power change, an added object that gets a
/// page of its own.
pub fn sharded_edits() -> Vec<serde_json::Value> {
    vec![
        json!({"edit": "move_object", "object": "short_box",
               "transform": {"translation": [0.1, 0.3, 0.5]}}),
        json!({"edit": "modify_light", "light": "ceiling_light",
               "change": {"intensity": {"lumens": 1800.0}}}),
        json!({"edit": "add_object", "name": "plate", "mesh": "short_box",
               "materials": ["white"],
               "transform": {"translation": [0.0, 0.02, 0.0], "scale": [2.8, 0.05, 2.8]}}),
    ]
}
