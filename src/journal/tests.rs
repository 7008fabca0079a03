use super::*;

const MOVE: &str = r#"{"edit":"move_object","object":1,"transform":{"translation":[0,1,0]}}"#;

#[test]
fn comments_and_blank_lines_are_skipped_and_bad_lines_named() {
    let log = read_edits(&format!("# header\n\n{MOVE}\n{MOVE}\n")).unwrap();
    assert_eq!(log.edits.len(), 2);
    assert_eq!(log.edits[0].line, 3);
    assert!(log.torn_tail.is_none());
    let (line, err) =
        read_edits(&format!("{MOVE}\n{{\"edit\":\"teleport\"}}\n{MOVE}\n")).unwrap_err();
    assert_eq!(line, 2);
    assert!(err.contains("teleport"), "{err}");
}

fn origin() -> Origin {
    Origin {
        format: Origin::FORMAT.into(),
        scene: "demo:cornell".into(),
        scene_hash: String::new(),
        settings: "s".into(),
    }
}

/// Appends bytes behind the journal's back: what a crash or a failing disk leaves.
fn append_raw(path: &Path, bytes: &[u8]) {
    let mut f = std::fs::OpenOptions::new().append(true).open(path).unwrap();
    f.write_all(bytes).unwrap();
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("kiln-journal-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

#[test]
fn a_batch_counts_only_whole() {
    let whole = read_edits(&format!("{MOVE}\n# batch 2\n{MOVE}\n{MOVE}\n{MOVE}\n")).unwrap();
    assert_eq!(whole.edits.len(), 4);
    assert!(whole.torn_tail.is_none());
    // Cut short after one of its three edits: none of the batch counts.
    let cut = read_edits(&format!("{MOVE}\n# batch 3\n{MOVE}\n")).unwrap();
    assert_eq!(cut.edits.len(), 1);
    assert_eq!(cut.torn_tail, Some(2));
    // ... or in the middle of its second edit's line.
    let torn = read_edits(&format!("# batch 2\n{MOVE}\n{}", &MOVE[..20])).unwrap();
    assert!(torn.edits.is_empty());
    assert_eq!(torn.torn_tail, Some(1));
    // A batch header inside a batch is damage, not a crash.
    let (line, err) = read_edits(&format!("# batch 2\n{MOVE}\n# batch 2\n")).unwrap_err();
    assert_eq!(line, 3);
    assert!(err.contains("line 1"), "{err}");
}

fn move_to(x: u32) -> Edit {
    serde_json::from_str(&format!(
        r#"{{"edit":"move_object","object":1,"transform":{{"translation":[{x},1,0]}}}}"#
    ))
    .unwrap()
}

/// A journal of `records` appends, alternately one edit and a batch of two.
fn journal_of(dir: &Path, records: u32) -> Vec<Edit> {
    let (mut j, _, _) = Journal::open(dir, &origin()).unwrap();
    let mut all = Vec::new();
    for r in 0..records {
        let batch: Vec<Edit> = (0..1 + r % 2).map(|k| move_to(r * 10 + k)).collect();
        j.append(&batch).unwrap();
        all.extend(batch);
    }
    all
}

fn edits_of(log: &EditLog) -> Vec<Edit> {
    log.edits.iter().map(|e| e.edit.clone()).collect()
}

/// Found by fuzzing (`fuzz/fuzz_targets/read_journal.rs`): a torn record header after
/// an older journal's batch that is not whole is damage, not a torn tail to cut there.
#[test]
fn a_record_after_an_unfinished_batch_is_damage() {
    let (line, err) = read_edits("# batch 1\n\n\n# record # b 8888888     \"\"~").unwrap_err();
    assert_eq!(line, 4);
    assert!(err.contains("line 1"), "{err}");
    let text = format!("# batch 2\n{MOVE}\n# record 1 1 00000000\n{MOVE}\n");
    assert_eq!(read_edits(&text).unwrap_err().0, 3);
}

#[test]
fn records_read_back_verified() {
    let dir = temp_dir("records");
    let written = journal_of(&dir, 5);
    let (j, log, recovery) = Journal::open(&dir, &origin()).unwrap();
    assert_eq!(edits_of(&log), written);
    assert_eq!((log.records, log.unverified, j.len()), (5, 0, 7));
    assert!(recovery.notes.is_empty(), "{:?}", recovery.notes);
    let text = std::fs::read_to_string(dir.join(EDITS_FILE)).unwrap();
    assert!(text.starts_with("# record 1 1 "), "{text}");
    assert_eq!(std::fs::read_to_string(dir.join(HEAD_FILE)).unwrap(), "5\n");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A crash in the middle of an append, on a journal whose lines end in CRLF: the torn
/// record is cut at its byte offset (not one computed from lines without their `\r`),
/// its bytes kept in a side file the note names; restarted three times, every
/// acknowledged edit is still there.
#[test]
fn a_torn_record_in_a_crlf_journal_is_cut_exactly_and_kept_aside() {
    let dir = temp_dir("crlf");
    let written = journal_of(&dir, 6);
    let path = dir.join(EDITS_FILE);
    let crlf = std::fs::read_to_string(&path)
        .unwrap()
        .replace('\n', "\r\n");
    std::fs::write(&path, &crlf).unwrap();
    let torn = "# record 7 2 00000000\r\n{\"edit\":\"move_obj";
    append_raw(&path, torn.as_bytes());
    for restart in 0..3 {
        let (j, log, recovery) = Journal::open(&dir, &origin()).unwrap();
        assert_eq!(edits_of(&log), written, "restart {restart}");
        assert_eq!(j.len(), 9);
        if restart == 0 {
            assert_eq!(recovery.notes.len(), 1, "{:?}", recovery.notes);
            assert!(
                recovery.notes[0].contains("edits.jsonl.torn-1"),
                "{:?}",
                recovery.notes
            );
            assert_eq!(
                std::fs::read_to_string(dir.join("edits.jsonl.torn-1")).unwrap(),
                torn
            );
            assert_eq!(std::fs::read_to_string(&path).unwrap(), crlf);
        } else {
            assert!(recovery.notes.is_empty(), "{:?}", recovery.notes);
        }
    }
    // Appending after it continues the records.
    let (mut j, _, _) = Journal::open(&dir, &origin()).unwrap();
    j.append(&[move_to(99)]).unwrap();
    let log = read_edits_file(&path).unwrap();
    assert_eq!((log.records, log.edits.len()), (7, 10));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Damage that is not a crash refuses to start, says where and what to do, and leaves
/// every file as it was: a truncation into acknowledged records, a record missing from
/// the middle, a changed edit, a repeated line, an edit slipped in outside a record, a
/// missing origin.
#[test]
fn damage_is_refused_with_the_line_and_nothing_is_cut() {
    let dir = temp_dir("damage");
    journal_of(&dir, 10);
    let path = dir.join(EDITS_FILE);
    let good = std::fs::read_to_string(&path).unwrap();
    let lines: Vec<&str> = good.lines().collect();
    let join = |l: &[&str]| l.iter().map(|x| format!("{x}\n")).collect::<String>();
    let cases: Vec<(&str, String, &str)> = vec![
        (
            "truncated to 45%",
            good[..good.len() * 45 / 100].to_string(),
            "acknowledged edits are missing",
        ),
        (
            "cut at a record boundary",
            join(&lines[..6]),
            "acknowledged edits are missing",
        ),
        (
            "a record removed",
            join(&[&lines[..2], &lines[5..]].concat()),
            "records are missing or repeated",
        ),
        (
            "an edit changed",
            good.replacen("\"object\":1", "\"object\":2", 1),
            "does not match its checksum",
        ),
        (
            "a line repeated",
            join(&[&lines[..4], &lines[3..]].concat()),
            "checksum",
        ),
        (
            "an edit outside a record",
            format!("{good}{}\n", lines[1]),
            "outside any record",
        ),
    ];
    for (what, text, says) in cases {
        std::fs::write(&path, &text).unwrap();
        let err = Journal::open(&dir, &origin())
            .err()
            .unwrap_or_else(|| panic!("{what}: opened"));
        assert!(matches!(err, JournalError::Damaged(_)), "{what}: {err:?}");
        let err = err.to_string();
        assert!(err.contains("edits.jsonl"), "{what}: {err}");
        assert!(err.contains(says), "{what}: {err}");
        assert!(err.contains("restore it from a backup"), "{what}: {err}");
        assert_eq!(
            std::fs::read_to_string(&path).unwrap(),
            text,
            "{what}: the file changed"
        );
        assert!(!dir.join("edits.jsonl.torn-1").exists(), "{what}");
    }
    std::fs::write(&path, &good).unwrap();
    std::fs::remove_file(dir.join(ORIGIN_FILE)).unwrap();
    let err = Journal::open(&dir, &origin()).err().unwrap();
    assert!(matches!(err, JournalError::Damaged(_)), "{err:?}");
    let err = err.to_string();
    assert!(err.contains("origin.json is missing"), "{err}");
    assert!(!dir.join(ORIGIN_FILE).exists(), "the origin was rewritten");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// An older journal (bare lines and `# batch N`, no head) still loads, with a note; a
/// batch it has cut short by a crash is cut off on reopen.
#[test]
fn an_older_journal_loads_unverified() {
    let dir = temp_dir("older");
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(EDITS_FILE);
    std::fs::write(
        &path,
        format!("{MOVE}\n# batch 2\n{MOVE}\n{MOVE}\n# batch 3\n{MOVE}\n"),
    )
    .unwrap();
    write_synced(
        &dir.join(ORIGIN_FILE),
        serde_json::to_string(&origin()).unwrap().as_bytes(),
    )
    .unwrap();
    let (mut j, log, recovery) = Journal::open(&dir, &origin()).unwrap();
    assert_eq!((log.edits.len(), log.unverified, log.records), (3, 3, 0));
    assert!(
        recovery
            .notes
            .iter()
            .any(|n| n.contains("without checksums")),
        "{:?}",
        recovery.notes
    );
    assert!(
        recovery.notes.iter().any(|n| n.contains("cut short")),
        "{:?}",
        recovery.notes
    );
    assert_eq!(
        std::fs::read_to_string(&path).unwrap(),
        format!("{MOVE}\n# batch 2\n{MOVE}\n{MOVE}\n")
    );
    // New appends are records after the older lines.
    j.append(&[move_to(1)]).unwrap();
    let log = read_edits_file(&path).unwrap();
    assert_eq!((log.edits.len(), log.unverified, log.records), (4, 3, 1));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_failed_append_leaves_the_journal_as_it_was() {
    let dir = temp_dir("failed");
    let (mut j, _, _) = Journal::open(&dir, &origin()).unwrap();
    let edit: Edit = serde_json::from_str(MOVE).unwrap();
    j.append(std::slice::from_ref(&edit)).unwrap();
    let path = dir.join(EDITS_FILE);
    let acknowledged = std::fs::read_to_string(&path).unwrap();
    // A write that got half way before the disk filled up: the bytes it left, then a
    // device that takes no more.
    append_raw(&path, &MOVE.as_bytes()[..30]);
    j.file = std::fs::OpenOptions::new()
        .write(true)
        .open("/dev/full")
        .unwrap();
    let err = j.append(&[edit.clone(), edit.clone()]).unwrap_err();
    assert!(matches!(err, JournalError::Io { .. }), "{err:?}");
    assert!(err.to_string().contains("appending"), "{err}");
    assert_eq!(std::fs::read_to_string(&path).unwrap(), acknowledged);
    assert_eq!(j.len(), 1);
    // Where the file cannot even be cut back, nothing more is acknowledged.
    j.path = dir.join("gone").join(EDITS_FILE);
    assert!(j.append(std::slice::from_ref(&edit)).is_err());
    let err = j.append(std::slice::from_ref(&edit)).unwrap_err();
    assert!(matches!(err, JournalError::Refusing { .. }), "{err:?}");
    assert!(err.to_string().contains("takes no more edits"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn another_scene_is_refused() {
    let dir = temp_dir("scene");
    journal_of(&dir, 2);
    let other = Origin {
        scene: "demo:warehouse".into(),
        ..origin()
    };
    match Journal::open(&dir, &other).err().unwrap() {
        JournalError::OtherOrigin { recorded, ours, .. } => {
            assert_eq!(recorded.scene, "demo:cornell");
            assert_eq!(ours.scene, "demo:warehouse");
        }
        other => panic!("{other:?}"),
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
