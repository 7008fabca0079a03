//! The edit journal: one JSON [`Edit`] per line, appended and fsynced before the server
//! acknowledges it. The same file is the edit log `kiln replay` reads and CI replays: one
//! format, one parser ([`read_edits`]).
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
    /// A last line without its newline that does not parse: an append cut short by a crash.
    /// It was never acknowledged (the ack follows the fsync of the whole line), so it is
    /// dropped; the line number is kept for the warning.
    pub torn_tail: Option<usize>,
}

/// Parses an edit log: one JSON edit per line; blank lines and lines starting with `#` are
/// skipped. Any other line that does not parse is an error: its line number and why.
pub fn read_edits(text: &str) -> Result<EditLog, (usize, String)> {
    let mut log = EditLog::default();
    let ends_with_newline = text.ends_with('\n');
    let count = text.lines().count();
    for (i, raw) in text.lines().enumerate() {
        let line = raw.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        match serde_json::from_str::<Edit>(line) {
            Ok(edit) => log.edits.push(LoggedEdit { line: i + 1, edit }),
            Err(_) if i + 1 == count && !ends_with_newline => log.torn_tail = Some(i + 1),
            Err(e) => return Err((i + 1, e.to_string())),
        }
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
            // Cut the torn line off so the next append starts on a line of its own.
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
        let appended = log.edits.len() as u64;
        Ok((
            Journal {
                path,
                file,
                appended,
            },
            log,
        ))
    }

    /// Appends edits as one write and fsyncs: when this returns Ok they survive a crash.
    pub fn append(&mut self, edits: &[Edit]) -> Result<(), String> {
        let mut buf = Vec::new();
        for e in edits {
            serde_json::to_writer(&mut buf, e).map_err(|e| e.to_string())?;
            buf.push(b'\n');
        }
        self.file
            .write_all(&buf)
            .and_then(|_| self.file.sync_data())
            .map_err(|e| format!("appending to {}: {e}", self.path.display()))?;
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

    #[test]
    fn a_torn_last_line_is_dropped_and_cut_on_reopen() {
        let dir = std::env::temp_dir().join(format!("kiln-journal-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let origin = Origin {
            format: Origin::FORMAT.into(),
            scene: "demo:cornell".into(),
            scene_hash: String::new(),
            settings: "s".into(),
        };
        let (mut j, log) = Journal::open(&dir, &origin).unwrap();
        assert!(log.edits.is_empty());
        let edit: Edit = serde_json::from_str(MOVE).unwrap();
        j.append(&[edit.clone(), edit.clone()]).unwrap();
        drop(j);
        // A crash in the middle of the third append.
        let path = dir.join(EDITS_FILE);
        let mut f = std::fs::OpenOptions::new()
            .append(true)
            .open(&path)
            .unwrap();
        f.write_all(&MOVE.as_bytes()[..20]).unwrap();
        drop(f);
        let (mut j, log) = Journal::open(&dir, &origin).unwrap();
        assert_eq!(log.edits.len(), 2);
        assert_eq!(log.torn_tail, Some(3));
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
