//! The edit journal: the edits a server acknowledged, appended and fsynced before each
//! acknowledgement. The same file is the edit log `kiln replay` reads and CI replays: one
//! format, one parser ([`read_edits`]).
//!
//! Every append is one *record*: a header `# record SEQ N CRC` and the N edits of the batch,
//! one JSON [`Edit`] per line. SEQ counts the records from 1 without gaps; CRC is the CRC-32
//! (IEEE) of the N lines, each with its `\n`. To any other reader the header is a comment. So:
//! - a record cut short by a crash is the last one, incomplete (fewer than N lines, or its
//!   last line without its newline); it was never acknowledged, and recovery cuts it off,
//!   keeping its bytes in a side file it names;
//! - anything else — a gap or repeat in SEQ, a checksum that does not match, an edit outside
//!   a record after the first record, a record with other lines in it — is damage, and
//!   reading refuses with `file:line` and what to do;
//! - a truncation at or before acknowledged records is told from a crash by `head`, a file
//!   the journal rewrites (unsynced) after each fsynced append with the last SEQ: an
//!   acknowledged record is missing when the journal ends before `head`'s SEQ. (It is
//!   written after the fsync, so after a crash it can only lag behind the journal.)
//! - CRLF line ends (an editor, a checkout) are read as LF: checksums and line numbers are
//!   those of the text, offsets those of the bytes.
//!
//! Logs without records — journals of older versions (`# batch N` headers) and edit logs
//! written by hand for `kiln replay` — still load: their edits are *unverified*, said in a
//! note. A journal directory holds `edits.jsonl`, `head` and `origin.json`, which names the
//! scene the edits start from: a server restarted on the journal refuses a different scene,
//! and a journal whose `origin.json` is missing (its edits' scene unknown).

pub mod nats;

use crate::scene::Edit;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};

/// File of the edits inside a journal directory.
pub const EDITS_FILE: &str = "edits.jsonl";
/// File naming the scene the journal starts from.
pub const ORIGIN_FILE: &str = "origin.json";
/// File holding the SEQ of the last acknowledged record.
pub const HEAD_FILE: &str = "head";
/// A copy of the scene file the journal starts from (a GLB: one file, nothing beside it),
/// so that `kiln replay JOURNAL_DIR` needs nothing else.
pub const SCENE_FILE: &str = "scene.glb";

/// What reading, opening or appending to a journal can fail with.
#[derive(Debug, thiserror::Error)]
pub enum JournalError {
    /// A file could not be read or written (`what` says which and how).
    #[error("{what}: {source}")]
    Io {
        what: String,
        #[source]
        source: std::io::Error,
    },
    /// A log whose text is not an edit log: the file and line are named.
    #[error("{}:{line}: {message}", file.display())]
    Parse {
        file: PathBuf,
        line: usize,
        message: String,
    },
    /// A journal directory that is not whole (a missing origin, acknowledged edits missing,
    /// damage): refused with what to do, changing nothing on disk.
    #[error("{0}")]
    Damaged(String),
    /// The NATS server or its JetStream refused or failed (the journal in NATS, [`nats`]).
    #[error("NATS: {0}")]
    Nats(String),
    /// A journal recorded on another scene or with other settings than the server's.
    #[error("journal {} was recorded on scene {} with settings {}; this server has {} with {}", dir.display(), recorded.scene, recorded.settings, ours.scene, ours.settings)]
    OtherOrigin {
        dir: PathBuf,
        recorded: Box<Origin>,
        ours: Box<Origin>,
    },
    /// The journal refuses appends: an earlier failed append could not be cut back.
    #[error("{} takes no more edits: {why}", path.display())]
    Refusing { path: PathBuf, why: String },
}

/// The error of an I/O failure, saying what was being done.
fn io(what: impl std::fmt::Display) -> impl FnOnce(std::io::Error) -> JournalError {
    move |source| JournalError::Io {
        what: what.to_string(),
        source,
    }
}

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
    /// The first line of an append cut short by a crash, if the log ends in one: an
    /// incomplete last record, a last line without its newline that does not parse, or a
    /// `# batch N` header with fewer than N edits after it. It was never acknowledged (the
    /// ack follows the fsync of the whole append), so it and everything after it are
    /// dropped; the line number is kept for the warning.
    pub torn_tail: Option<usize>,
    /// Byte offset where that tail starts (where the file is cut).
    pub torn_offset: Option<u64>,
    /// SEQ of the last whole record (0: none).
    pub records: u64,
    /// Edits outside any record (an older journal or a hand-written log): not verified.
    pub unverified: usize,
}

/// The header of a batch of `n` edits (older journals): `# batch n`.
fn batch_header(line: &str) -> Option<usize> {
    line.strip_prefix("# batch ")?.trim().parse().ok()
}

/// The header of a record: `# record SEQ N CRC` → (SEQ, N, CRC); None for other lines, an
/// error for a `# record` line that does not parse.
fn record_header(line: &str) -> Option<Result<(u64, usize, u32), String>> {
    let rest = line.strip_prefix("# record ")?;
    let parts: Vec<&str> = rest.split_ascii_whitespace().collect();
    let parsed = match parts[..] {
        [seq, n, crc] => seq
            .parse::<u64>()
            .ok()
            .zip(n.parse::<usize>().ok())
            .zip(u32::from_str_radix(crc, 16).ok().filter(|_| crc.len() == 8))
            .map(|((seq, n), crc)| (seq, n, crc)),
        _ => None,
    };
    Some(parsed.ok_or_else(|| format!("a record header that does not parse: `{line}`")))
}

/// The checksum of a record's lines (each counted with a `\n`).
fn record_crc<'a>(lines: impl IntoIterator<Item = &'a str>) -> u32 {
    let mut h = crc32fast::Hasher::new();
    for l in lines {
        h.update(l.as_bytes());
        h.update(b"\n");
    }
    h.finalize()
}

/// One line of a log: its byte offset, its text without the line end (`\n` or `\r\n`),
/// and whether it had a `\n`.
struct Line<'a> {
    offset: usize,
    text: &'a str,
    complete: bool,
}

fn split_lines(text: &str) -> Vec<Line<'_>> {
    let mut out = Vec::new();
    let mut offset = 0;
    for raw in text.split_inclusive('\n') {
        let complete = raw.ends_with('\n');
        let body = raw.strip_suffix('\n').unwrap_or(raw);
        let body = body.strip_suffix('\r').unwrap_or(body);
        out.push(Line {
            offset,
            text: body,
            complete,
        });
        offset += raw.len();
    }
    out
}

/// Parses an edit log ([module docs](self)): records, and outside them (before the first
/// record) bare edits and `# batch N` groups of older journals; blank lines and other `#`
/// lines are skipped outside records. Damage is an error: its line number and why.
pub fn read_edits(text: &str) -> Result<EditLog, (usize, String)> {
    let mut log = EditLog::default();
    let lines = split_lines(text);
    let count = lines.len();
    let torn = |log: &mut EditLog, line: &Line, number: usize| {
        log.torn_tail = Some(number);
        log.torn_offset = Some(line.offset as u64);
    };
    // An older journal's batch being read: its header's line, edits still expected, edits
    // before it, its header's offset.
    let mut batch: Option<(usize, usize, usize, usize)> = None;
    let mut i = 0;
    while i < count {
        let line = &lines[i];
        let number = i + 1;
        let trimmed = line.text.trim();
        if let Some(header) = record_header(trimmed) {
            // An older journal's batch must be whole before any record (found by fuzzing:
            // a torn record header after a cut-short batch was cut at the header, leaving
            // the batch torn behind it).
            if let Some((at, missing, _, _)) = batch {
                return Err((
                    number,
                    format!(
                        "a record starts with {missing} edits of the batch at line {at} missing"
                    ),
                ));
            }
            let last = i + 1 == count;
            let (seq, n, crc) = match header {
                Ok(h) => h,
                Err(_) if last && !line.complete => {
                    torn(&mut log, line, number);
                    return Ok(log);
                }
                Err(e) => return Err((number, e)),
            };
            if seq != log.records + 1 {
                return Err((
                    number,
                    format!(
                        "record {seq} follows record {}: records are missing or repeated",
                        log.records
                    ),
                ));
            }
            let body: Vec<&Line> = lines[i + 1..count.min(i + 1 + n)].iter().collect();
            let cut_short = body.len() < n || body.iter().any(|l| !l.complete) || !line.complete;
            if cut_short && i + 1 + n >= count {
                // The record reaches the end of the file incomplete: the append a crash cut.
                torn(&mut log, line, number);
                return Ok(log);
            }
            if record_crc(body.iter().map(|l| l.text)) != crc {
                return Err((
                    number,
                    format!("record {seq} ({n} edits) does not match its checksum: lines were changed, lost or added"),
                ));
            }
            for (k, l) in body.iter().enumerate() {
                let edit = serde_json::from_str::<Edit>(l.text.trim())
                    .map_err(|e| (number + 1 + k, e.to_string()))?;
                log.edits.push(LoggedEdit {
                    line: number + 1 + k,
                    edit,
                });
            }
            log.records = seq;
            i += 1 + n;
            continue;
        }
        if let Some(n) = batch_header(trimmed) {
            if log.records > 0 {
                return Err((
                    number,
                    "an older journal's batch header after a record".into(),
                ));
            }
            if let Some((at, missing, _, _)) = batch {
                return Err((
                    number,
                    format!(
                        "a batch starts with {missing} edits of the batch at line {at} missing"
                    ),
                ));
            }
            batch = (n > 0).then_some((number, n, log.edits.len(), line.offset));
            i += 1;
            continue;
        }
        if trimmed.is_empty() || trimmed.starts_with('#') {
            i += 1;
            continue;
        }
        match serde_json::from_str::<Edit>(trimmed) {
            Ok(_) if log.records > 0 => {
                return Err((
                    number,
                    "an edit outside any record, after the records began: the journal was edited or damaged".into(),
                ));
            }
            Ok(edit) => {
                log.edits.push(LoggedEdit { line: number, edit });
                log.unverified += 1;
                if let Some((at, missing, before, offset)) = batch {
                    batch = (missing > 1).then_some((at, missing - 1, before, offset));
                }
            }
            Err(_) if i + 1 == count && !line.complete => {
                match batch.take() {
                    Some((at, _, before, offset)) => {
                        log.edits.truncate(before);
                        log.torn_tail = Some(at);
                        log.torn_offset = Some(offset as u64);
                    }
                    None => torn(&mut log, line, number),
                }
                log.unverified = log.edits.len();
                return Ok(log);
            }
            Err(e) => return Err((number, e.to_string())),
        }
        i += 1;
    }
    if let Some((at, _, before, offset)) = batch {
        // The log ends inside a batch: it was never acknowledged; none of it counts.
        log.edits.truncate(before);
        log.unverified = log.edits.len();
        log.torn_tail = Some(at);
        log.torn_offset = Some(offset as u64);
    }
    Ok(log)
}

/// Reads an edit log file.
pub fn read_edits_file(path: &Path) -> Result<EditLog, JournalError> {
    let bytes = std::fs::read(path).map_err(io(format_args!("reading {}", path.display())))?;
    let text = std::str::from_utf8(&bytes).map_err(|e| {
        let line = bytes[..e.valid_up_to()]
            .iter()
            .filter(|&&b| b == b'\n')
            .count()
            + 1;
        JournalError::Parse {
            file: path.to_path_buf(),
            line,
            message: "not UTF-8 text".into(),
        }
    })?;
    read_edits(text).map_err(|(line, message)| JournalError::Parse {
        file: path.to_path_buf(),
        line,
        message,
    })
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

    /// Reads the origin a journal directory records.
    pub fn read(dir: &Path) -> Result<Origin, JournalError> {
        let path = dir.join(ORIGIN_FILE);
        let text = std::fs::read_to_string(&path)
            .map_err(io(format_args!("reading {}", path.display())))?;
        let origin: Origin = serde_json::from_str(&text)
            .map_err(|e| JournalError::Damaged(format!("{}: {e}", path.display())))?;
        if origin.format != Origin::FORMAT {
            return Err(JournalError::Damaged(format!(
                "{}: format '{}' is not {}",
                path.display(),
                origin.format,
                Origin::FORMAT
            )));
        }
        Ok(origin)
    }
}

impl Origin {
    /// The scene this origin names: a demo built here, or a scene file (`file:`, `upload:`)
    /// from `bytes`, which must hash as the origin says.
    pub fn scene(&self, bytes: Option<&[u8]>) -> Result<crate::scene::Scene, String> {
        if let Some(rest) = self.scene.strip_prefix("demo:") {
            let (name, size) = match rest.split_once(':') {
                Some((n, s)) => (
                    n,
                    Some(
                        s.parse::<f32>()
                            .map_err(|_| format!("scene '{}' has a bad size", self.scene))?,
                    ),
                ),
                None => (rest, None),
            };
            return crate::scene::demo::build(name, size).map_err(|e| e.to_string());
        }
        if !(self.scene.starts_with("file:") || self.scene.starts_with(UPLOAD_PREFIX)) {
            return Err(format!(
                "scene '{}' is neither demo:, file: nor upload:",
                self.scene
            ));
        }
        let bytes =
            bytes.ok_or_else(|| format!("{} is a scene file, and none was kept", self.scene))?;
        if fnv1a_hex(bytes) != self.scene_hash {
            return Err(format!(
                "the kept scene is not {} (its bytes differ)",
                self.scene
            ));
        }
        crate::scene::gltf_import::load_slice(bytes, None)
            .map(|i| i.scene)
            .map_err(|e| format!("{}: {e}", self.scene))
    }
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

/// One record's bytes ([module docs](self)): the header `# record SEQ N CRC`, then the N
/// edits, one JSON line each.
pub fn record_bytes(seq: u64, edits: &[Edit]) -> Vec<u8> {
    let lines: Vec<String> = edits
        .iter()
        .map(|e| serde_json::to_string(e).expect("an edit serializes"))
        .collect();
    let mut buf = Vec::new();
    writeln!(
        buf,
        "# record {seq} {} {:08x}",
        lines.len(),
        record_crc(lines.iter().map(String::as_str))
    )
    .expect("writing to a Vec");
    for l in &lines {
        buf.extend_from_slice(l.as_bytes());
        buf.push(b'\n');
    }
    buf
}

/// An open journal, appending.
pub struct Journal {
    path: PathBuf,
    head: PathBuf,
    file: std::fs::File,
    appended: u64,
    /// SEQ of the last record.
    records: u64,
    /// The file's length after the last acknowledged append: a failed append is cut back to it.
    length: u64,
    /// Why the journal takes no more edits: a failed append that could not be cut off again
    /// (what is on disk is then unknown, so nothing more is acknowledged).
    broken: Option<String>,
}

/// What opening a journal found and did that its operator should hear of.
#[derive(Debug, Default)]
pub struct Recovery {
    /// Warnings, each a sentence.
    pub notes: Vec<String>,
}

impl Journal {
    /// Keeps a copy of the scene file beside the edits ([`SCENE_FILE`]) unless one is there;
    /// the origin's hash says whether it is the right one.
    pub fn keep_scene(dir: &Path, bytes: &[u8]) -> Result<(), JournalError> {
        let path = dir.join(SCENE_FILE);
        if path.exists() {
            return Ok(());
        }
        write_synced(&path, bytes)
    }

    /// Opens (or creates) the journal in `dir` for `origin`; returns it with the edits it
    /// already holds and what recovery did. A journal recorded on another scene or other
    /// settings, one whose origin is missing, and a damaged one ([module docs](self)) are
    /// errors that change nothing on disk.
    pub fn open(dir: &Path, origin: &Origin) -> Result<(Journal, EditLog, Recovery), JournalError> {
        std::fs::create_dir_all(dir).map_err(io(format_args!("creating {}", dir.display())))?;
        let origin_path = dir.join(ORIGIN_FILE);
        let path = dir.join(EDITS_FILE);
        let head = dir.join(HEAD_FILE);
        let mut recovery = Recovery::default();
        let damaged = |what: String| {
            JournalError::Damaged(format!(
                "{what}. The journal is damaged and was left as it is: restore it from a backup, or move {} aside to start from the scene alone",
                dir.display()
            ))
        };
        let has_edits = std::fs::metadata(&path).is_ok_and(|m| m.len() > 0);
        if origin_path.exists() {
            let text = std::fs::read_to_string(&origin_path)
                .map_err(io(format_args!("reading {}", origin_path.display())))?;
            let recorded: Origin = serde_json::from_str(&text)
                .map_err(|e| damaged(format!("{}: {e}", origin_path.display())))?;
            if &recorded != origin {
                return Err(JournalError::OtherOrigin {
                    dir: dir.to_path_buf(),
                    recorded: Box::new(recorded),
                    ours: Box::new(origin.clone()),
                });
            }
        } else if has_edits {
            return Err(damaged(format!(
                "{} is missing: the scene the edits in {} start from is unknown",
                origin_path.display(),
                path.display()
            )));
        }
        let log = if path.exists() {
            read_edits_file(&path).map_err(|e| damaged(e.to_string()))?
        } else {
            EditLog::default()
        };
        // The last acknowledged record, as `head` says: the journal must reach it.
        match std::fs::read_to_string(&head) {
            Ok(text) => match text.trim().parse::<u64>() {
                Ok(acknowledged) if acknowledged > log.records => {
                    return Err(damaged(format!(
                        "{} ends at record {} but record {acknowledged} was acknowledged ({}): acknowledged edits are missing, the file was truncated",
                        path.display(),
                        log.records,
                        head.display()
                    )));
                }
                Ok(_) => {}
                Err(_) => recovery.notes.push(format!(
                    "{} does not hold a record number; the journal's length could not be checked",
                    head.display()
                )),
            },
            Err(_) if log.records > 0 => recovery.notes.push(format!(
                "{} is missing; the journal's length could not be checked",
                head.display()
            )),
            Err(_) => {}
        }
        if log.unverified > 0 {
            recovery.notes.push(format!(
                "{}: {} edits without checksums (an older journal); they are not verified",
                path.display(),
                log.unverified
            ));
        }
        if let (Some(line), Some(offset)) = (log.torn_tail, log.torn_offset) {
            // Cut the torn append off so the next one starts on a line of its own, keeping
            // its bytes beside the journal.
            let bytes =
                std::fs::read(&path).map_err(io(format_args!("reading {}", path.display())))?;
            let side = (1..)
                .map(|k| dir.join(format!("{EDITS_FILE}.torn-{k}")))
                .find(|p| !p.exists())
                .expect("a free name");
            write_synced(&side, &bytes[offset as usize..])?;
            let f = std::fs::OpenOptions::new()
                .write(true)
                .open(&path)
                .map_err(io(format_args!("opening {}", path.display())))?;
            f.set_len(offset)
                .and_then(|_| f.sync_all())
                .map_err(io(format_args!("truncating {}", path.display())))?;
            recovery.notes.push(format!(
                "{}:{line}: the last append was cut short by a crash (never acknowledged); its {} bytes were cut off and kept in {}",
                path.display(),
                bytes.len() - offset as usize,
                side.display()
            ));
        }
        if !origin_path.exists() {
            let text = serde_json::to_string_pretty(origin).expect("an origin serializes");
            write_synced(&origin_path, text.as_bytes())?;
        }
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(io(format_args!("opening {}", path.display())))?;
        let length = file
            .metadata()
            .map_err(io(format_args!("reading the size of {}", path.display())))?
            .len();
        let appended = log.edits.len() as u64;
        Ok((
            Journal {
                path,
                head,
                file,
                appended,
                records: log.records,
                length,
                broken: None,
            },
            log,
            recovery,
        ))
    }

    /// Appends edits as one record ([module docs](self)) in one write and fsyncs: when this
    /// returns Ok they survive a crash. When it fails the file is cut back to what it held
    /// before, so the journal stays exactly the acknowledged edits; if even that fails, the
    /// journal refuses every later append.
    pub fn append(&mut self, edits: &[Edit]) -> Result<(), JournalError> {
        if let Some(why) = &self.broken {
            return Err(JournalError::Refusing {
                path: self.path.clone(),
                why: why.clone(),
            });
        }
        let seq = self.records + 1;
        let buf = record_bytes(seq, edits);
        let written = self
            .file
            .write_all(&buf)
            .and_then(|_| self.file.sync_data());
        if let Err(e) = written {
            let what = format!("appending to {}", self.path.display());
            // Through a handle of its own: the appending one may be what failed.
            let cut = std::fs::OpenOptions::new()
                .write(true)
                .open(&self.path)
                .and_then(|f| f.set_len(self.length).and_then(|_| f.sync_all()));
            if let Err(c) = cut {
                self.broken = Some(format!("{what}: {e}; cutting it back failed: {c}"));
            }
            return Err(JournalError::Io { what, source: e });
        }
        self.length += buf.len() as u64;
        self.appended += edits.len() as u64;
        self.records = seq;
        // Unsynced: after a crash it can only lag behind the journal (module docs). A
        // failure here loses only the truncation check, not an edit.
        if let Err(e) = std::fs::write(&self.head, format!("{seq}\n")) {
            tracing::warn!("journal: writing {}: {e}", self.head.display());
        }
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

    /// Starts the journal in `dir` over from an uploaded scene (issue 16): the journal there
    /// is moved whole into `dir/before-N/` (the first free N), the scene's GLB is kept as
    /// [`SCENE_FILE`] and `origin` names it, so a restart and `kiln replay` start from it.
    /// The new GLB is written and synced before anything is moved; if a move fails, what
    /// was moved is put back. Returns the new, empty journal and where the old one went.
    pub fn start_over(
        dir: &Path,
        origin: &Origin,
        glb: &[u8],
    ) -> Result<(Journal, Option<PathBuf>), JournalError> {
        std::fs::create_dir_all(dir).map_err(io(format_args!("creating {}", dir.display())))?;
        let incoming = dir.join(format!("{SCENE_FILE}.incoming"));
        write_synced(&incoming, glb)?;
        let present: Vec<&str> = [EDITS_FILE, HEAD_FILE, ORIGIN_FILE, SCENE_FILE]
            .into_iter()
            .filter(|f| dir.join(f).exists())
            .collect();
        let mut aside = None;
        if !present.is_empty() {
            let to = (1..)
                .map(|k| dir.join(format!("before-{k}")))
                .find(|p| !p.exists())
                .expect("a free name");
            std::fs::create_dir(&to).map_err(io(format_args!("creating {}", to.display())))?;
            let mut moved = Vec::new();
            for f in &present {
                if let Err(e) = std::fs::rename(dir.join(f), to.join(f)) {
                    for m in &moved {
                        let _ = std::fs::rename(to.join(m), dir.join(m));
                    }
                    let _ = std::fs::remove_dir(&to);
                    let _ = std::fs::remove_file(&incoming);
                    return Err(io(format_args!("moving {} aside", dir.join(f).display()))(
                        e,
                    ));
                }
                moved.push(*f);
            }
            aside = Some(to);
        }
        std::fs::rename(&incoming, dir.join(SCENE_FILE))
            .map_err(io(format_args!("renaming {}", incoming.display())))?;
        let (journal, _, _) = Journal::open(dir, origin)?;
        Ok((journal, aside))
    }
}

/// The origin of a journal that starts from an uploaded scene (`upload:NAME`), if `dir`
/// holds one: a server restarted on the journal serves that scene, from the journal's own
/// copy, whatever scene it was started with.
pub fn uploaded_origin(dir: &Path) -> Option<Origin> {
    let origin = Origin::read(dir).ok()?;
    origin.scene.starts_with(UPLOAD_PREFIX).then_some(origin)
}

/// How an uploaded scene is named in an origin: `upload:NAME`.
pub const UPLOAD_PREFIX: &str = "upload:";

fn write_synced(path: &Path, bytes: &[u8]) -> Result<(), JournalError> {
    let mut f =
        std::fs::File::create(path).map_err(io(format_args!("creating {}", path.display())))?;
    f.write_all(bytes)
        .and_then(|_| f.sync_all())
        .map_err(io(format_args!("writing {}", path.display())))
}

#[cfg(test)]
mod tests;
