//! The journal in NATS JetStream (issue 20, its first part): the same records as the file
//! journal ([`super::record_bytes`]), one message each, in a stream with file storage, and
//! acknowledged by the stream before the server acknowledges the edit. The scene they start
//! from is in the JetStream object store beside them (its origin, and the GLB of a scene
//! file), so a reader needs nothing but the URL and the log's name.
//!
//! For a log named `KEY`: the stream `KILN_KEY` holds the subject `kiln.KEY.edits`, and the
//! object store bucket `kiln_KEY` holds `origin.json` and `scene.glb`. Each record is
//! published with the message id `KEY-SEQ` (JetStream drops a repeat within its duplicate
//! window) and the expected last stream sequence SEQ − 1, so a second server appending to
//! the same log is refused instead of interleaving its records.

use super::{read_edits, record_bytes, EditLog, JournalError, Origin};
use crate::scene::Edit;
use async_nats::jetstream::{self, object_store, stream};
use tokio::io::AsyncReadExt;

/// The object holding the log's origin.
const ORIGIN_OBJECT: &str = "origin.json";
/// The object holding the scene file the log starts from.
const SCENE_OBJECT: &str = "scene.glb";

fn nats_error(what: &str) -> impl Fn(&dyn std::fmt::Display) -> JournalError + '_ {
    move |e| JournalError::Nats(format!("{what}: {e}"))
}

/// A log name: 1 to 64 letters, digits, `-` or `_` (stream, subject and bucket names are
/// made of it).
pub fn check_key(key: &str) -> Result<(), String> {
    if key.is_empty()
        || key.len() > 64
        || !key
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
    {
        return Err(format!(
            "log name {key:?}: 1 to 64 letters, digits, '-' or '_'"
        ));
    }
    Ok(())
}

/// The log name a scene gets when none is given: its origin's scene with every other
/// character as `_` (`demo:cornell` → `demo_cornell`).
pub fn default_key(origin: &Origin) -> String {
    let key: String = origin
        .scene
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' {
                c
            } else {
                '_'
            }
        })
        .take(64)
        .collect();
    if key.is_empty() {
        "scene".into()
    } else {
        key
    }
}

/// An open log, appending.
pub struct NatsJournal {
    runtime: tokio::runtime::Handle,
    js: jetstream::Context,
    key: String,
    subject: String,
    /// SEQ of the last record (and so the stream's last sequence).
    records: u64,
    appended: u64,
}

async fn connect(url: &str) -> Result<jetstream::Context, JournalError> {
    let client = async_nats::connect(url)
        .await
        .map_err(|e| JournalError::Nats(format!("connecting to {url}: {e}")))?;
    Ok(jetstream::new(client))
}

/// The stream's last sequence: the SEQ of the last record.
async fn last_sequence(stream: &stream::Stream) -> Result<u64, JournalError> {
    Ok(stream
        .get_info()
        .await
        .map_err(|e| nats_error("reading the stream's state")(&e))?
        .state
        .last_sequence)
}

/// Record `seq`'s text, as it was appended.
async fn record_text(stream: &stream::Stream, seq: u64) -> Result<String, JournalError> {
    let m = stream
        .get_raw_message(seq)
        .await
        .map_err(|e| JournalError::Nats(format!("reading record {seq}: {e}")))?;
    String::from_utf8(m.payload.to_vec())
        .map_err(|_| JournalError::Damaged(format!("record {seq} is not UTF-8 text")))
}

/// Every record the stream holds, read in order and checked like a journal file.
async fn read_stream(
    js: &jetstream::Context,
    key: &str,
) -> Result<Option<(EditLog, u64)>, JournalError> {
    let name = format!("KILN_{key}");
    let Ok(stream) = js.get_stream(&name).await else {
        return Ok(None);
    };
    let last = last_sequence(&stream).await?;
    let mut text = String::new();
    for seq in 1..=last {
        text.push_str(&record_text(&stream, seq).await?);
    }
    let log = read_edits(&text).map_err(|(line, message)| JournalError::Parse {
        file: format!("nats:{name}").into(),
        line,
        message,
    })?;
    Ok(Some((log, last)))
}

pub(crate) async fn read_object(
    store: &object_store::ObjectStore,
    name: &str,
) -> Result<Option<Vec<u8>>, JournalError> {
    let Ok(mut object) = store.get(name).await else {
        return Ok(None);
    };
    let mut bytes = Vec::new();
    object
        .read_to_end(&mut bytes)
        .await
        .map_err(|e| JournalError::Nats(format!("reading {name}: {e}")))?;
    Ok(Some(bytes))
}

impl NatsJournal {
    /// Connects to `url` and opens (or creates) log `key` for `origin`: returns it with the
    /// edits it already holds. A log recorded on another scene or other settings is refused,
    /// changing nothing. `scene_glb` (a scene file's bytes) is kept beside the log the first
    /// time. Call from within a tokio runtime; [`NatsJournal::append`] then blocks on it from
    /// any other thread.
    pub async fn open(
        url: &str,
        key: &str,
        origin: &Origin,
        scene_glb: Option<&[u8]>,
    ) -> Result<(NatsJournal, EditLog), JournalError> {
        check_key(key).map_err(JournalError::Damaged)?;
        let js = connect(url).await?;
        let bucket = format!("kiln_{key}");
        let store = match js.get_object_store(&bucket).await {
            Ok(s) => s,
            Err(_) => js
                .create_object_store(object_store::Config {
                    bucket: bucket.clone(),
                    description: Some("a kiln edit log's scene".into()),
                    storage: stream::StorageType::File,
                    ..Default::default()
                })
                .await
                .map_err(|e| nats_error("creating the object store")(&e))?,
        };
        match read_object(&store, ORIGIN_OBJECT).await? {
            Some(bytes) => {
                let held: Origin = serde_json::from_slice(&bytes)
                    .map_err(|e| JournalError::Damaged(format!("{bucket}/{ORIGIN_OBJECT}: {e}")))?;
                if &held != origin {
                    return Err(JournalError::Damaged(format!(
                        "the NATS log {key} starts from {} with settings {}, not {} with {}: \
                         name another log (--nats-log) or delete this one",
                        held.scene, held.settings, origin.scene, origin.settings
                    )));
                }
            }
            None => {
                if let Some(glb) = scene_glb {
                    store
                        .put(SCENE_OBJECT, &mut &glb[..])
                        .await
                        .map_err(|e| nats_error("keeping the scene")(&e))?;
                }
                let json = serde_json::to_vec(origin).expect("an origin serializes");
                store
                    .put(ORIGIN_OBJECT, &mut &json[..])
                    .await
                    .map_err(|e| nats_error("keeping the origin")(&e))?;
            }
        }
        let subject = format!("kiln.{key}.edits");
        js.get_or_create_stream(stream::Config {
            name: format!("KILN_{key}"),
            subjects: vec![subject.clone()],
            storage: stream::StorageType::File,
            description: Some("a kiln server's acknowledged edits, one record a message".into()),
            ..Default::default()
        })
        .await
        .map_err(|e| nats_error("opening the stream")(&e))?;
        let (log, records) = read_stream(&js, key).await?.unwrap_or_default();
        let appended = log.edits.len() as u64;
        Ok((
            NatsJournal {
                runtime: tokio::runtime::Handle::current(),
                js,
                key: key.into(),
                subject,
                records,
                appended,
            },
            log,
        ))
    }

    /// Appends edits as one record and waits for the stream's acknowledgement: when this
    /// returns Ok they are stored as the stream's configuration promises. Blocks; call it
    /// off the runtime's threads (the gate's own thread).
    pub fn append(&mut self, edits: &[Edit]) -> Result<(), JournalError> {
        let seq = self.records + 1;
        let message = jetstream::message::PublishMessage::build()
            .payload(record_bytes(seq, edits).into())
            .message_id(format!("{}-{seq}", self.key))
            .expected_last_sequence(self.records);
        let js = self.js.clone();
        let subject = self.subject.clone();
        self.runtime
            .block_on(async move {
                js.send_publish(subject, message)
                    .await
                    .map_err(|e| e.to_string())?
                    .await
                    .map_err(|e| e.to_string())
            })
            .map_err(|e| JournalError::Nats(format!("appending record {seq}: {e}")))?;
        self.records = seq;
        self.appended += edits.len() as u64;
        Ok(())
    }

    /// Edits in the log (restored plus appended).
    pub fn len(&self) -> u64 {
        self.appended
    }

    pub fn is_empty(&self) -> bool {
        self.appended == 0
    }
}

/// One record's edits, checked: its header names SEQ `seq` and as many edits as follow,
/// with their CRC ([module docs](super); the file journal's header parser and checksum).
fn parse_record(text: &str, seq: u64) -> Result<(Vec<Edit>, u32), String> {
    let mut lines = text.lines();
    let header = lines.next().unwrap_or_default();
    let (s, n, crc) = super::record_header(header)
        .unwrap_or_else(|| Err(format!("record {seq}: its header is {header:?}")))?;
    let edit_lines: Vec<&str> = lines.collect();
    if s != seq || n != edit_lines.len() {
        return Err(format!(
            "record {seq}: its header says record {s} of {n} edits, with {} after it",
            edit_lines.len()
        ));
    }
    if super::record_crc(edit_lines.iter().copied()) != crc {
        return Err(format!("record {seq}: the checksum does not match"));
    }
    let edits = edit_lines
        .iter()
        .map(|l| serde_json::from_str(l).map_err(|e| format!("record {seq}: {e}")))
        .collect::<Result<_, _>>()?;
    Ok((edits, crc))
}

/// A log followed as it grows: the records after the ones already read.
pub struct Follower {
    stream: stream::Stream,
    /// SEQ of the last record read.
    pub records: u64,
    /// The checksum of that record's edits (0 before the first): what ties a shard snapshot
    /// to this log ([`crate::sharding::snapshot`]).
    pub last_crc: u32,
}

impl Follower {
    /// The records appended since the last call (none while the log has not grown), each's
    /// edits in order.
    pub async fn next_records(&mut self) -> Result<Vec<Vec<Edit>>, JournalError> {
        self.records_through(u64::MAX).await
    }

    /// As [`Follower::next_records`], but none after record `last`.
    pub async fn records_through(&mut self, last: u64) -> Result<Vec<Vec<Edit>>, JournalError> {
        let last = last_sequence(&self.stream).await?.min(last);
        let mut out = Vec::new();
        for seq in self.records + 1..=last {
            let text = record_text(&self.stream, seq).await?;
            let (edits, crc) = parse_record(&text, seq).map_err(JournalError::Damaged)?;
            out.push(edits);
            self.records = seq;
            self.last_crc = crc;
        }
        Ok(out)
    }
}

/// Log `key`'s origin and the scene file it keeps (if any), with a connection to its
/// JetStream; None where there is no such log.
async fn open_log(
    url: &str,
    key: &str,
) -> Result<Option<(jetstream::Context, Origin, Option<Vec<u8>>)>, JournalError> {
    check_key(key).map_err(JournalError::Damaged)?;
    let js = connect(url).await?;
    let Ok(store) = js.get_object_store(format!("kiln_{key}")).await else {
        return Ok(None);
    };
    let Some(origin) = read_object(&store, ORIGIN_OBJECT).await? else {
        return Ok(None);
    };
    let origin: Origin = serde_json::from_slice(&origin)
        .map_err(|e| JournalError::Damaged(format!("kiln_{key}/{ORIGIN_OBJECT}: {e}")))?;
    let scene = read_object(&store, SCENE_OBJECT).await?;
    Ok(Some((js, origin, scene)))
}

/// Opens log `key` to follow it from its first record: with its origin and the scene file it
/// keeps (if any). None where there is no such log yet.
pub async fn follow(
    url: &str,
    key: &str,
) -> Result<Option<(Origin, Option<Vec<u8>>, Follower)>, JournalError> {
    let Some((js, origin, scene)) = open_log(url, key).await? else {
        return Ok(None);
    };
    let Ok(stream) = js.get_stream(format!("KILN_{key}")).await else {
        return Ok(None);
    };
    Ok(Some((
        origin,
        scene,
        Follower {
            stream,
            records: 0,
            last_crc: 0,
        },
    )))
}

/// What a log holds, read without opening it for appending: its origin, the scene file it
/// keeps (if any) and its edits. None where there is no such log.
pub async fn read(
    url: &str,
    key: &str,
) -> Result<Option<(Origin, Option<Vec<u8>>, EditLog)>, JournalError> {
    let Some((js, origin, scene)) = open_log(url, key).await? else {
        return Ok(None);
    };
    let log = read_stream(&js, key)
        .await?
        .map(|(log, _)| log)
        .unwrap_or_default();
    Ok(Some((origin, scene, log)))
}
