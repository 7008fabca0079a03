//! Crash safety: `kiln serve` killed with SIGKILL mid-session and restarted on its journal
//! reaches the same converged lightmap as a server that ran the same edits uninterrupted,
//! and every acknowledged edit is in the journal.

mod server_support;

use serde_json::json;
use server_support::*;
use std::ffi::OsStr;
use std::net::SocketAddr;
use std::path::Path;
use std::process::{Child, Stdio};

/// Starts `kiln serve` on a journal; its stderr goes to `stderr.log` beside the journal.
fn spawn(journal: &Path, token_file: &Path) -> (Child, SocketAddr) {
    let log = std::fs::File::create(journal.with_extension("stderr.log")).unwrap();
    let mut args: Vec<&OsStr> = small_bake("cornell", "4")
        .into_iter()
        .map(OsStr::new)
        .collect();
    args.extend([OsStr::new("--journal"), journal.as_os_str()]);
    args.extend([OsStr::new("--token-file"), token_file.as_os_str()]);
    spawn_serve(&args, Stdio::from(log))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_killed_server_restarts_on_its_journal_and_converges_to_the_same_lightmap() {
    let base = std::env::temp_dir().join(format!("kiln-crash-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    std::fs::create_dir_all(&base).unwrap();
    let token = "crash-test-token-0123456789";
    let token_file = base.join("token");
    std::fs::write(&token_file, format!("{token}\n")).unwrap();
    let journal = base.join("journal");

    let (mut child, addr) = spawn(&journal, &token_file);
    let acked = acknowledged_then_killed(addr, token, &mut child).await;
    // What a crash part way through writing a record of three edits leaves: its header
    // and one of its edits. It was never acknowledged, so none of it may come back.
    let edits_file = journal.join("edits.jsonl");
    let log = kiln::journal::read_edits_file(&edits_file).unwrap();
    let journaled = log.edits.len() as u64;
    let mut torn = std::fs::OpenOptions::new()
        .append(true)
        .open(&edits_file)
        .unwrap();
    use std::io::Write;
    write!(
        torn,
        "# record {} 3 0badc0de\n{}\n",
        log.records + 1,
        session_edit(99)["edit"]
    )
    .unwrap();
    drop(torn);

    let (mut child, addr) = spawn(&journal, &token_file);
    let h = wait_converged(addr).await;
    let restored = h["journal_length"].as_u64().unwrap();
    assert!(
        restored >= acked,
        "{restored} edits restored, {acked} were acknowledged"
    );
    assert_eq!(restored, journaled, "the torn batch is not restored");
    // The cut-off is said on stderr, through the log (tracing's warning).
    let said = std::fs::read_to_string(journal.with_extension("stderr.log")).unwrap();
    assert!(
        said.lines()
            .any(|l| l.contains("WARN") && l.contains("journal:")),
        "no journal warning on stderr: {said}"
    );
    assert_eq!(
        h["epoch"].as_u64().unwrap(),
        restored,
        "one epoch per restored edit"
    );
    let (_, after_crash) = server_page(addr, 0).await;
    let scene_of = |addr| async move {
        let mut c = Client::connect(addr).await;
        c.hello("viewer", None).await;
        c.request(json!({"type": "scene", "id": "s"})).await["objects"].clone()
    };
    let restored_scene = scene_of(addr).await;
    child.kill().unwrap();
    child.wait().unwrap();

    // The same edits, uninterrupted, on a fresh journal.
    let (mut child, addr) = spawn(&base.join("journal-reference"), &token_file);
    let mut editor = Client::connect(addr).await;
    editor.hello("editor", Some(token)).await;
    for i in 0..restored as usize {
        assert_eq!(editor.request(session_edit(i)).await["type"], "ack");
    }
    wait_converged(addr).await;
    let (_, reference) = server_page(addr, 0).await;
    // Ids are stable across the restart: the added object has the same id, name and
    // placement in the restored scene as in the uninterrupted one.
    let reference_scene = scene_of(addr).await;
    assert_eq!(restored_scene, reference_scene);
    let added = restored_scene
        .as_array()
        .unwrap()
        .iter()
        .find(|o| o["name"] == "added_box")
        .expect("the added object is restored");
    assert_eq!(added["id"], 7);
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(
        bits(&after_crash) == bits(&reference),
        "restarted lightmap differs"
    );
    assert!(after_crash.iter().flatten().any(|&x| x > 0.0));

    // The journal is what `kiln replay` reads: the same edits, one per line.
    let log = kiln::journal::read_edits_file(&journal.join("edits.jsonl")).unwrap();
    assert_eq!(log.edits.len() as u64, restored);
    std::fs::remove_dir_all(&base).unwrap();
}
