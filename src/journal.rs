//! The edit journal: one JSON [`Edit`] per line, appended and fsynced before the server
//! acknowledges it. The same file is the edit log `kiln replay` reads and CI replays: one
//! format, one parser ([`read_edits`]). A batch of several edits (accepted all or none) is
//! written after a `# batch N` line, a comment to any other reader: a batch cut short by a
//! crash has fewer than N edits after its header and is dropped whole, as it was never
//! acknowledged. A failed append is cut off again, so the file always holds exactly the
//! acknowledged edits plus, after a crash, at most one unacknowledged tail that reading drops.
//!
//! A journal directory holds `edits.jsonl` and `origin.json`, which names the scene the
//! edits start from so a server restarted on the journal refuses a different scene instead of
//! replaying edits whose ids mean something else there.

use crate::scene::Edit;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};

/// File of the edits inside a journal directory.
pub const EDITS_FILE: &str = "edits.jsonl";
/// File naming the scene the journal starts from.
pub const ORIGIN_FILE: &str = "origin.json";

/// An edit read from a log, with its 1-based line number.
#[derive(Clone, Debug, PartialEq)]
pub struct LoggedEdit {
    pub line: usize,
    pub edit: Edit,
}

/// What reading an edit log found.
#[derive(Debug, Default)]
pub struct EditLog {
    pub edits: Vec<LoggedEdit>,
    /// The first line of an append cut short by a crash, if the log ends in one: a last line
    /// without its newline that does not parse, or a `# batch N` header with fewer than N
    /// edits after it. It was never acknowledged (the ack follows the fsync of the whole
    /// append), so it and everything after it are dropped; the line number is kept for the
    /// warning and for cutting the file there.
    pub torn_tail: Option<usize>,
}

/// The header of a batch of `n` edits: `# batch n`.
fn batch_header(line: &str) -> Option<usize> {
    line.strip_prefix("# batch ")?.trim().parse().ok()
}

/// Parses an edit log: one JSON edit per line; blank lines and lines starting with `#` are
/// skipped (a `# batch N` header makes the next N edits one batch). Any other line that does
/// not parse is an error: its line number and why.
pub fn read_edits(text: &str) -> Result<EditLog, (usize, String)> {
    let mut log = EditLog::default();
    let ends_with_newline = text.ends_with('\n');
    let count = text.lines().count();
    // The batch being read: its header's line, edits still expected, edits before it.
    let mut batch: Option<(usize, usize, usize)> = None;
    for (i, raw) in text.lines().enumerate() {
        let line = raw.trim();
        if let Some(n) = batch_header(line) {
            if let Some((at, missing, _)) = batch {
                return Err((
                    i + 1,
                    format!(
                        "a batch starts with {missing} edits of the batch at line {at} missing"
                    ),
                ));
            }
            batch = (n > 0).then_some((i + 1, n, log.edits.len()));
            continue;
        }
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        match serde_json::from_str::<Edit>(line) {
            Ok(edit) => {
                log.edits.push(LoggedEdit { line: i + 1, edit });
                if let Some((at, missing, before)) = batch {
                    batch = (missing > 1).then_some((at, missing - 1, before));
                }
            }
            Err(_) if i + 1 == count && !ends_with_newline => {
                log.torn_tail = Some(i + 1);
            }
            Err(e) => return Err((i + 1, e.to_string())),
        }
    }
    if let Some((at, _, before)) = batch {
        // The log ends inside a batch: it was never acknowledged; none of it counts.
        log.edits.truncate(before);
        log.torn_tail = Some(at);
    }
    Ok(log)
}

/// Reads an edit log file.
pub fn read_edits_file(path: &Path) -> Result<EditLog, String> {
    let text =
        std::fs::read_to_string(path).map_err(|e| format!("reading {}: {e}", path.display()))?;
    read_edits(&text).map_err(|(line, e)| format!("{}:{line}: {e}", path.display()))
}

/// Where a journal's scene came from; compared on restart.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Origin {
    pub format: String,
    /// `demo:NAME[:SIZE]` or `file:NAME`.
    pub scene: String,
    /// FNV-1a 64 of the scene file's bytes (hex); empty for demo scenes.
    pub scene_hash: String,
    /// The bake settings that decide the result (paths, budget, density, …), as text.
    pub settings: String,
}

impl Origin {
    pub const FORMAT: &'static str = "kiln-journal-1";
}

/// FNV-1a 64 of some bytes, as hex: identifies a scene file without a crypto dependency.
pub fn fnv1a_hex(bytes: &[u8]) -> String {
    let mut h: u64 = 0xcbf29ce484222325;
    for b in bytes {
        h ^= *b as u64;
        h = h.wrapping_mul(0x100000001b3);
    }
    format!("{h:016x}")
}

/// An open journal, appending.
pub struct Journal {
    path: PathBuf,
    file: std::fs::File,
    appended: u64,
    /// The file's length after the last acknowledged append: a failed append is cut back to it.
    length: u64,
    /// Why the journal takes no more edits: a failed append that could not be cut off again
    /// (what is on disk is then unknown, so nothing more is acknowledged).
    broken: Option<String>,
}

impl Journal {
    /// Opens (or creates) the journal in `dir` for `origin`; returns it with the edits it
    /// already holds. A journal recorded on another scene or other settings is an error.
    pub fn open(dir: &Path, origin: &Origin) -> Result<(Journal, EditLog), String> {
        std::fs::create_dir_all(dir).map_err(|e| format!("creating {}: {e}", dir.display()))?;
        let origin_path = dir.join(ORIGIN_FILE);
        let path = dir.join(EDITS_FILE);
        if origin_path.exists() {
            let text = std::fs::read_to_string(&origin_path)
                .map_err(|e| format!("reading {}: {e}", origin_path.display()))?;
            let recorded: Origin = serde_json::from_str(&text)
                .map_err(|e| format!("{}: {e}", origin_path.display()))?;
            if &recorded != origin {
                return Err(format!(
                    "journal {} was recorded on scene {} with settings {}; this server has {} with {}",
                    dir.display(),
                    recorded.scene,
                    recorded.settings,
                    origin.scene,
                    origin.settings
                ));
            }
        } else {
            let text = serde_json::to_string_pretty(origin).map_err(|e| e.to_string())?;
            write_synced(&origin_path, text.as_bytes())?;
        }
        let log = if path.exists() {
            read_edits_file(&path)?
        } else {
            EditLog::default()
        };
        if let Some(line) = log.torn_tail {
            // Cut the torn append off so the next one starts on a line of its own.
            let text = std::fs::read_to_string(&path).map_err(|e| e.to_string())?;
            let keep: usize = text.lines().take(line - 1).map(|l| l.len() + 1).sum();
            let f = std::fs::OpenOptions::new()
                .write(true)
                .open(&path)
                .map_err(|e| format!("{}: {e}", path.display()))?;
            f.set_len(keep as u64)
                .and_then(|_| f.sync_all())
                .map_err(|e| format!("truncating {}: {e}", path.display()))?;
        }
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(|e| format!("opening {}: {e}", path.display()))?;
        let length = file
            .metadata()
            .map_err(|e| format!("{}: {e}", path.display()))?
            .len();
        let appended = log.edits.len() as u64;
        Ok((
            Journal {
                path,
                file,
                appended,
                length,
                broken: None,
            },
            log,
        ))
    }

    /// Appends edits — a batch of several after its `# batch N` header — as one write and
    /// fsyncs: when this returns Ok they survive a crash. When it fails the file is cut back
    /// to what it held before, so the journal stays exactly the acknowledged edits; if even
    /// that fails, the journal refuses every later append.
    pub fn append(&mut self, edits: &[Edit]) -> Result<(), String> {
        if let Some(why) = &self.broken {
            return Err(format!(
                "{} takes no more edits: {why}",
                self.path.display()
            ));
        }
        let mut buf = Vec::new();
        if edits.len() > 1 {
            writeln!(buf, "# batch {}", edits.len()).map_err(|e| e.to_string())?;
        }
        for e in edits {
            serde_json::to_writer(&mut buf, e).map_err(|e| e.to_string())?;
            buf.push(b'\n');
        }
        let written = self
            .file
            .write_all(&buf)
            .and_then(|_| self.file.sync_data());
        if let Err(e) = written {
            let error = format!("appending to {}: {e}", self.path.display());
            // Through a handle of its own: the appending one may be what failed.
            let cut = std::fs::OpenOptions::new()
                .write(true)
                .open(&self.path)
                .and_then(|f| f.set_len(self.length).and_then(|_| f.sync_all()));
            if let Err(c) = cut {
                self.broken = Some(format!("{error}; cutting it back failed: {c}"));
            }
            return Err(error);
        }
        self.length += buf.len() as u64;
        self.appended += edits.len() as u64;
        Ok(())
    }

    /// Edits in the journal (restored plus appended).
    pub fn len(&self) -> u64 {
        self.appended
    }

    pub fn is_empty(&self) -> bool {
        self.appended == 0
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

fn write_synced(path: &Path, bytes: &[u8]) -> Result<(), String> {
    let mut f =
        std::fs::File::create(path).map_err(|e| format!("creating {}: {e}", path.display()))?;
    f.write_all(bytes)
        .and_then(|_| f.sync_all())
        .map_err(|e| format!("writing {}: {e}", path.display()))
}

#[cfg(test)]
mod tests {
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

    #[test]
    fn a_batch_cut_short_by_a_crash_is_cut_off_on_reopen() {
        let dir = temp_dir("batch");
        let (mut j, _) = Journal::open(&dir, &origin()).unwrap();
        let edit: Edit = serde_json::from_str(MOVE).unwrap();
        j.append(std::slice::from_ref(&edit)).unwrap();
        j.append(&[edit.clone(), edit.clone()]).unwrap();
        assert_eq!(j.len(), 3);
        drop(j);
        let path = dir.join(EDITS_FILE);
        let acknowledged = std::fs::read_to_string(&path).unwrap();
        // A crash part way through a batch of three: its header and one edit reached the disk.
        append_raw(&path, format!("# batch 3\n{MOVE}\n").as_bytes());
        let (j, log) = Journal::open(&dir, &origin()).unwrap();
        assert_eq!((log.edits.len(), j.len()), (3, 3));
        assert_eq!(std::fs::read_to_string(&path).unwrap(), acknowledged);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_failed_append_leaves_the_journal_as_it_was() {
        let dir = temp_dir("failed");
        let (mut j, _) = Journal::open(&dir, &origin()).unwrap();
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
        assert!(err.contains("appending"), "{err}");
        assert_eq!(std::fs::read_to_string(&path).unwrap(), acknowledged);
        assert_eq!(j.len(), 1);
        // Where the file cannot even be cut back, nothing more is acknowledged.
        j.path = dir.join("gone").join(EDITS_FILE);
        assert!(j.append(std::slice::from_ref(&edit)).is_err());
        let err = j.append(std::slice::from_ref(&edit)).unwrap_err();
        assert!(err.contains("takes no more edits"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_torn_last_line_is_dropped_and_cut_on_reopen() {
        let dir = temp_dir("torn");
        let origin = origin();
        let (mut j, log) = Journal::open(&dir, &origin).unwrap();
        assert!(log.edits.is_empty());
        let edit: Edit = serde_json::from_str(MOVE).unwrap();
        j.append(&[edit.clone(), edit.clone()]).unwrap();
        drop(j);
        // A crash in the middle of the next append (the batch took lines 1–3).
        let path = dir.join(EDITS_FILE);
        append_raw(&path, &MOVE.as_bytes()[..20]);
        let (mut j, log) = Journal::open(&dir, &origin).unwrap();
        assert_eq!(log.edits.len(), 2);
        assert_eq!(log.torn_tail, Some(4));
        j.append(std::slice::from_ref(&edit)).unwrap();
        let log = read_edits_file(&path).unwrap();
        assert_eq!(log.edits.len(), 3);
        assert!(log.torn_tail.is_none());
        // Another scene is refused.
        let other = Origin {
            scene: "demo:warehouse".into(),
            ..origin
        };
        assert!(Journal::open(&dir, &other)
            .err()
            .unwrap()
            .contains("demo:cornell"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
