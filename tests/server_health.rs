//! Health checks of the real `kiln serve`: an engine whose steps fail answers 503 on
//! `/healthz` with the reason, says so on stderr through the log, and `/metrics` carries the
//! build, process and health gauges.

mod server_support;

use server_support::*;
use std::ffi::OsStr;
use std::process::Stdio;
use std::time::{Duration, Instant};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_failed_engine_answers_503_and_says_why_on_stderr() {
    let dir = std::env::temp_dir().join(format!("kiln-health-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let log_path = dir.join("stderr.log");
    let log = std::fs::File::create(&log_path).unwrap();
    let mut args = small_bake("cornell", "4");
    args.extend(["--step-updates", "2"]);
    let args: Vec<&OsStr> = args.into_iter().map(OsStr::new).collect();

    // A healthy server first: 200, status ok, no reasons, and the process metrics.
    let (mut child, addr) = spawn_serve(&args, Stdio::null());
    let h = health(addr).await;
    assert_eq!(h["status"], "ok");
    assert_eq!(h["reasons"].as_array().unwrap().len(), 0);
    let (status, _, body) = http_get(addr, "/metrics").await;
    assert_eq!(status, 200);
    let metrics = String::from_utf8(body).unwrap();
    for name in [
        "kiln_build_info{version=",
        "kiln_healthy 1",
        "process_resident_memory_bytes",
        "process_cpu_seconds_total",
        "process_start_time_seconds",
    ] {
        assert!(metrics.contains(name), "no {name} in /metrics:\n{metrics}");
    }
    child.kill().unwrap();
    child.wait().unwrap();

    // Steps that fail (the injected fault stands in for a lost device).
    let mut failing = args.clone();
    failing.extend([OsStr::new("--fail-engine-after-steps"), OsStr::new("1")]);
    let (mut child, addr) = spawn_serve(&failing, Stdio::from(log));
    let start = Instant::now();
    let (status, body) = loop {
        let (status, _, body) = http_get(addr, "/healthz").await;
        if status != 200 || start.elapsed() > Duration::from_secs(60) {
            break (status, body);
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    assert_eq!(status, 503, "{}", String::from_utf8_lossy(&body));
    let h: serde_json::Value = serde_json::from_slice(&body).unwrap();
    assert_eq!(h["status"], "failing");
    assert_eq!(h["paused"], true);
    let reason = h["reasons"][0].as_str().unwrap();
    assert!(
        reason.contains("engine failed") && reason.contains("injected fault"),
        "{reason}"
    );
    let (_, _, body) = http_get(addr, "/metrics").await;
    assert!(String::from_utf8(body).unwrap().contains("kiln_healthy 0"));
    child.kill().unwrap();
    child.wait().unwrap();
    let said = std::fs::read_to_string(&log_path).unwrap();
    assert!(
        said.lines()
            .any(|l| l.contains("ERROR") && l.contains("engine step failed")),
        "no error on stderr: {said}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
