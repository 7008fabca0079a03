//! `kiln replay` as a CI step, through the real binary: a journal recorded by a real `kiln
//! serve` replays to that server's lightmap bit for bit with no flags; `--strict` and
//! `--expect` fail the run with their documented exit codes; usage errors exit 2; memory
//! does not grow with the number of edits.

mod server_support;

use serde_json::json;
use server_support::*;
use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

fn out_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("kiln-replay-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn kiln() -> Command {
    Command::new(env!("CARGO_BIN_EXE_kiln"))
}

fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(name)
}

/// Small settings for the cornell demo, as flags.
const SMALL: [&str; 8] = [
    "--paths",
    "3000",
    "--budget",
    "48",
    "--texel-density",
    "4",
    "--device",
    "cpu",
];

fn replay(args: &[&str]) -> Output {
    kiln().arg("replay").args(args).output().unwrap()
}

fn said(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).to_string()
}

/// A server on a GLB with a journal, edited over the websocket until converged; then
/// `kiln replay JOURNAL` with no flags writes the same lightmap, bit for bit.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_servers_journal_replays_to_its_lightmap_bit_for_bit() {
    let dir = out_dir("journal");
    let journal = dir.join("journal");
    let token = "replay-test-token-0123456789";
    let token_file = dir.join("token");
    std::fs::write(&token_file, token).unwrap();
    // Settings other than every default, so that replay must read them from the origin.
    let glb = data("cornell_point.glb");
    let args = [
        "--device",
        "cpu",
        "--paths",
        "2500",
        "--budget",
        "40",
        "--texel-density",
        "5",
        "--shadow-samples",
        "2",
        "--bounces",
        "2",
        "--k",
        "3",
        "--journal",
    ];
    let mut args: Vec<&OsStr> = args.iter().map(OsStr::new).collect();
    args.extend([journal.as_os_str(), OsStr::new("--token-file")]);
    args.extend([token_file.as_os_str(), glb.as_os_str()]);
    let (mut child, addr) = spawn_serve(&args, Stdio::null());
    let mut editor = Client::connect(addr).await;
    assert_eq!(editor.hello("editor", Some(token)).await["type"], "welcome");
    let edits = [
        json!({"edit": "move_object", "object": 2, "transform": {"translation": [0.3, 0.0, 0.2], "rotation": [0.0, 0.3, 0.0, 0.954]}}),
        json!({"edit": "modify_light", "light": 0, "change": {"intensity": {"lumens": 20000}}}),
        json!({"edit": "remove_object", "object": 1}),
    ];
    for (i, e) in edits.iter().enumerate() {
        let r = editor
            .request(json!({"type": "edit", "id": i, "edit": e}))
            .await;
        assert_eq!(r["type"], "ack", "{r}");
    }
    wait_converged(addr).await;
    let (_, served) = server_page(addr, 0).await;
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(
        journal.join("scene.glb").exists(),
        "the GLB is kept beside the journal"
    );

    let out = dir.join("replayed.exr");
    let o = replay(&[
        journal.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--progress",
        "none",
    ]);
    assert!(o.status.success(), "{}", said(&o));
    let (_, _, replayed) = kiln::lightmap::export::read_exr(&out).unwrap();
    assert!(served.iter().any(|v| v[0] > 0.0));
    assert!(
        bits(&replayed) == bits(&served),
        "the replayed lightmap differs from the server's"
    );
    // The journal fixes the scene and the settings: flags that would change them are a
    // usage error, not silently ignored.
    let o = replay(&[journal.to_str().unwrap(), "--paths", "100"]);
    assert_eq!(o.status.code(), Some(2), "{}", said(&o));
    assert!(said(&o).contains("--paths"), "{}", said(&o));
    let o = replay(&[journal.to_str().unwrap(), "--demo", "cornell"]);
    assert_eq!(o.status.code(), Some(2), "{}", said(&o));
    // Another scene file than the journal's is refused.
    let o = replay(&[
        journal.to_str().unwrap(),
        data("room_spots.glb").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", said(&o));
    assert!(said(&o).contains("not the scene"), "{}", said(&o));
    let _ = std::fs::remove_dir_all(&dir);
}

/// `--strict` turns a rejected edit into exit 3; `--expect` passes on the right golden
/// lightmap and fails with 4 on a perturbed one (5 with both); `--progress json` prints one
/// line per step and a summary.
#[test]
fn strict_and_expect_fail_the_run_with_their_codes() {
    let dir = out_dir("checks");
    let log = dir.join("edits.jsonl");
    std::fs::write(
        &log,
        "{\"edit\":\"move_object\",\"object\":6,\"transform\":{\"translation\":[0.1,0.3,0.2]}}\n\
         {\"edit\":\"remove_object\",\"object\":99}\n",
    )
    .unwrap();
    let golden = dir.join("golden.exr");
    let log_s = log.to_str().unwrap();
    let with = |extra: &[&str]| {
        let mut args = vec![log_s, "--demo", "cornell"];
        args.extend(SMALL);
        args.extend(extra);
        replay(&args)
    };
    // Without --strict a rejected edit is reported and the run passes.
    let o = with(&["--out", golden.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(0), "{}", said(&o));
    assert!(said(&o).contains("line 2: edit rejected"), "{}", said(&o));
    let o = with(&["--strict"]);
    assert_eq!(o.status.code(), Some(3), "{}", said(&o));

    // The golden file passes; one texel off by 0.5 lx fails an exact comparison and one with
    // --max-abs 0.1, and passes --max-abs 1.
    let o = with(&["--expect", golden.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(0), "{}", said(&o));
    let (w, h, mut values) = kiln::lightmap::export::read_exr(&golden).unwrap();
    let lit = values.iter().position(|v| v[1] > 1.0).unwrap();
    values[lit][1] += 0.5;
    let perturbed = dir.join("perturbed.exr");
    std::fs::write(
        &perturbed,
        kiln::lightmap::export::exr_bytes(w as u32, h as u32, &values).unwrap(),
    )
    .unwrap();
    let p = perturbed.to_str().unwrap();
    let o = with(&["--expect", p]);
    assert_eq!(o.status.code(), Some(4), "{}", said(&o));
    assert!(said(&o).contains("differs from --expect"), "{}", said(&o));
    let o = with(&["--expect", p, "--max-abs", "0.1"]);
    assert_eq!(o.status.code(), Some(4), "{}", said(&o));
    let o = with(&["--expect", p, "--max-abs", "1"]);
    assert_eq!(o.status.code(), Some(0), "{}", said(&o));
    // The RMS of one texel's 0.5 over every texel and channel is far below 0.01.
    let o = with(&["--expect", p, "--max-rms", "0.01"]);
    assert_eq!(o.status.code(), Some(0), "{}", said(&o));
    let o = with(&["--expect", p, "--strict"]);
    assert_eq!(o.status.code(), Some(5), "{}", said(&o));
    // A golden file of another size is a mismatch whatever the tolerance.
    let small = dir.join("small.exr");
    std::fs::write(
        &small,
        kiln::lightmap::export::exr_bytes(2, 2, &[[0.0; 3]; 4]).unwrap(),
    )
    .unwrap();
    let o = with(&["--expect", small.to_str().unwrap(), "--max-abs", "1e9"]);
    assert_eq!(o.status.code(), Some(4), "{}", said(&o));

    // JSON progress: a line per step of each accepted edit, then the summary.
    let o = with(&["--progress", "json"]);
    assert_eq!(o.status.code(), Some(0), "{}", said(&o));
    let lines: Vec<serde_json::Value> = String::from_utf8_lossy(&o.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let (summary, steps) = lines.split_last().unwrap();
    assert_eq!(summary["summary"], true);
    assert_eq!(summary["edits"], 2);
    assert_eq!(summary["rejected"], 1);
    assert_eq!(summary["converged"], true);
    assert!(steps.len() > 1);
    assert_eq!(steps[0]["step"], 0);
    assert!(steps[0]["pending_updates"].as_u64().unwrap() > 0);
    assert_eq!(steps.last().unwrap()["converged"], true);
    assert!(steps.iter().all(|s| s["line"] == 1 && s["epoch"] == 1));
    let _ = std::fs::remove_dir_all(&dir);
}

/// Usage errors exit 2 and name the problem.
#[test]
fn usage_errors_exit_2() {
    let dir = out_dir("usage");
    let log = dir.join("edits.jsonl");
    std::fs::write(&log, "").unwrap();
    let log = log.to_str().unwrap();
    let glb = data("cornell_point.glb");
    for (args, expect) in [
        (vec![log], "give the scene"),
        (
            vec![log, glb.to_str().unwrap(), "--demo", "cornell"],
            "cannot be used with",
        ),
        (vec![log, "--demo", "nowhere"], "nowhere"),
        (vec![log, "--demo", "cornell", "--until", "soon"], "soon"),
        (vec![log, "--demo", "cornell", "--max-rms", "1"], "--expect"),
        (vec![log, "--demo", "cornell", "--device", "tpu"], "tpu"),
    ] {
        let o = replay(&args);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", said(&o));
        assert!(said(&o).contains(expect), "{args:?}: {}", said(&o));
    }
    let o = kiln()
        .args([
            "bake",
            "--demo",
            "cornell",
            "--texel-density",
            "-1",
            "--out",
            "x.exr",
        ])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", said(&o));
    let _ = std::fs::remove_dir_all(&dir);
}

/// Memory is bounded by the engine, not the log: the peak of 10,000 edits stays within 1.5×
/// that of 10 (it used to clone every page's sums at every step).
#[test]
fn memory_does_not_grow_with_the_number_of_edits() {
    let dir = out_dir("memory");
    let peak = |edits: usize| {
        let log = dir.join(format!("edits-{edits}.jsonl"));
        let mut text = String::new();
        for i in 0..edits {
            // A box moved between five places: each move a new epoch with changed geometry.
            let x = 0.1 + 0.01 * (i % 5) as f32;
            text.push_str(&format!(
                "{{\"edit\":\"move_object\",\"object\":6,\"transform\":{{\"translation\":[{x},0.3,0.2]}}}}\n"
            ));
        }
        std::fs::write(&log, text).unwrap();
        // Settings as small as they go, so that 10,000 edits fit in a test.
        let args = [
            log.to_str().unwrap(),
            "--demo",
            "cornell",
            "--progress",
            "json",
            "--paths",
            "300",
            "--budget",
            "8",
            "--texel-density",
            "2",
            "--device",
            "cpu",
        ];
        let o = replay(&args);
        assert!(o.status.success(), "{}", said(&o));
        let stdout = String::from_utf8_lossy(&o.stdout).to_string();
        let summary: serde_json::Value =
            serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
        assert_eq!(summary["edits"], edits);
        summary["peak_rss_bytes"].as_u64().unwrap() as f64
    };
    let (few, many) = (peak(10), peak(10_000));
    assert!(
        many <= 1.5 * few,
        "peak memory {many} bytes for 10,000 edits, {few} for 10"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// `kiln replay` drives the engine through an edit log: rejected lines are reported with
/// the reason, every accepted edit converges (its error curve ends at zero), and the final
/// lightmap is written.
#[test]
fn replay_applies_an_edit_log_and_reports_error_curves() {
    let dir = out_dir("replay");
    let log = dir.join("edits.jsonl");
    std::fs::write(
        &log,
        "# a recorded session\n\
         {\"edit\":\"move_object\",\"object\":6,\"transform\":{\"translation\":[0.1,0.3,0.2],\"rotation\":[0,0.2,0,0.98]}}\n\
         \n\
         {\"edit\":\"modify_light\",\"light\":0,\"change\":{\"intensity\":{\"lumens\":2000}}}\n\
         {\"edit\":\"remove_object\",\"object\":99}\n",
    )
    .unwrap();
    let exr = dir.join("final.exr");
    let report = dir.join("report.json");
    let o = kiln()
        .args(["replay"])
        .arg(&log)
        .args(["--demo", "cornell"])
        .args(SMALL)
        .args(["--step-updates", "4", "--step-paths", "1000"])
        .arg("--out")
        .arg(&exr)
        .arg("--report")
        .arg(&report)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    let edits = doc["edits"].as_array().unwrap();
    assert_eq!(edits.len(), 3);
    assert_eq!(edits[0]["line"], 2);
    assert!(edits[2]["rejected"].as_str().unwrap().contains("99"));
    for e in &edits[..2] {
        let curve = e["curve"].as_array().unwrap();
        // Step 0 is the state right after the edit, before any update: its error is the
        // edit's whole error; small steps (4 updates) take several to remove it.
        assert_eq!(curve[0]["step"], 0);
        assert!(curve[0]["rms_error_lux"].as_f64().unwrap() > 0.0);
        assert!(curve.len() > 2, "{} steps", curve.len());
        assert_eq!(e["steps"].as_u64().unwrap() as usize, curve.len() - 1);
        assert_eq!(
            curve.last().unwrap()["rms_error_lux"].as_f64().unwrap(),
            0.0
        );
    }
    assert_eq!(doc["final_epoch"], 2);
    let (_, _, values) = kiln::lightmap::export::read_exr(&exr).unwrap();
    assert!(values.iter().any(|v| v[0] > 1.0));
    // A malformed line stops the replay with the line named.
    std::fs::write(&log, "{\"edit\":\"move_object\",\"object\":\"six\"}\n").unwrap();
    let o = kiln()
        .args(["replay"])
        .arg(&log)
        .args(["--demo", "cornell"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains(":1:"));
    let _ = std::fs::remove_dir_all(&dir);
}
