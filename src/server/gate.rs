//! The gate: every edit passes here, on its own thread, before the engine sees it. It keeps
//! the scene as the accepted edits leave it, validates each batch on a copy (all or none),
//! appends it to the journal and fsyncs, answers the client, and only then hands the batch to
//! the engine thread. An ack therefore costs a validation and an fsync, never an engine step,
//! and the engine applies exactly the journaled edits in journal order (the same scene logic
//! on the same states: what the gate accepted the engine cannot refuse).

use super::protocol::{Created, ErrorCode, Limits, ProtocolError};
use super::worker::{Command, Shared};
use crate::journal::nats::NatsJournal;
use crate::journal::Journal;
use crate::scene::{Edit, Scene, SceneState};
use std::sync::atomic::Ordering::Relaxed;
use std::sync::mpsc::{Receiver, Sender};
use std::sync::Arc;
use std::time::Instant;
use tokio::sync::oneshot;

/// What an accepted edit batch made.
#[derive(Clone, Debug)]
pub struct Accepted {
    pub epoch: u64,
    pub journal_length: u64,
    pub created: Created,
}

/// What a connection asks the gate to accept.
pub enum EditBatch {
    Edits(Vec<Edit>),
    /// `set_profile`: the edit is built here, on the accepted scene
    /// ([`super::assets::profile_edit`]).
    Profile {
        light: crate::scene::LightId,
        table: Arc<crate::scene::photometry::PhotometricTable>,
    },
    /// `PUT /scene`: a new scene, its engine already built, to serve from now on.
    Load(Box<Upload>),
}

/// An uploaded scene ready to take over.
pub struct Upload {
    pub engine: crate::engine::Engine,
    /// The GLB it was read from, kept beside the journal.
    pub glb: Vec<u8>,
    /// `upload:NAME`.
    pub origin_name: String,
    /// Told once the engine thread serves the scene (published).
    pub served: oneshot::Sender<()>,
}

/// An edit batch from a connection.
pub struct EditRequest {
    pub batch: EditBatch,
    /// Prefix of the field names in errors: `edit` or `edits`.
    pub field: &'static str,
    pub reply: oneshot::Sender<Result<Accepted, ProtocolError>>,
}

/// Where accepted edits are made durable before they are acknowledged.
pub enum EditJournal {
    /// A journal directory (`--journal`): appended and fsynced.
    File(Journal),
    /// A stream in NATS JetStream (`--nats`): published and acknowledged by the stream.
    Nats(NatsJournal),
}

impl EditJournal {
    fn append(&mut self, edits: &[Edit]) -> Result<(), crate::journal::JournalError> {
        match self {
            EditJournal::File(j) => j.append(edits),
            EditJournal::Nats(j) => j.append(edits),
        }
    }

    pub fn len(&self) -> u64 {
        match self {
            EditJournal::File(j) => j.len(),
            EditJournal::Nats(j) => j.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

pub struct Gate {
    /// The scene with every accepted edit applied.
    pub scene: Scene,
    pub journal: Option<EditJournal>,
    pub limits: Limits,
    pub shared: Arc<Shared>,
    pub engine: Sender<Command>,
}

impl Gate {
    /// Runs until every sender is gone.
    pub fn run(mut self, requests: Receiver<EditRequest>) {
        while let Ok(r) = requests.recv() {
            let t = Instant::now();
            let edits = match r.batch {
                EditBatch::Edits(e) => e,
                EditBatch::Load(upload) => {
                    let result = self.load(*upload);
                    let _ = r.reply.send(result);
                    continue;
                }
                EditBatch::Profile { light, table } => {
                    match super::assets::profile_edit(table, light, self.scene.current()) {
                        Ok(e) => vec![e],
                        Err(e) => {
                            self.shared.metrics.edits_rejected.fetch_add(1, Relaxed);
                            let _ = r.reply.send(Err(e));
                            continue;
                        }
                    }
                }
            };
            let result = self.admit(&edits, r.field);
            let m = &self.shared.metrics;
            match &result {
                Ok(a) => {
                    m.edits_accepted.fetch_add(edits.len() as u64, Relaxed);
                    self.shared.accepted_epoch.store(a.epoch, Relaxed);
                    self.shared.journal_length.store(a.journal_length, Relaxed);
                    m.command_queue.fetch_add(1, Relaxed);
                    if self.engine.send(Command::Apply { edits }).is_err() {
                        m.command_queue.fetch_sub(1, Relaxed);
                    }
                }
                Err(_) => {
                    m.edits_rejected.fetch_add(edits.len() as u64, Relaxed);
                }
            }
            m.edit_apply_seconds.observe(t.elapsed().as_secs_f64());
            let _ = r.reply.send(result);
        }
    }

    /// Makes an uploaded scene the one every later edit applies to: the journal starts over
    /// from it ([`Journal::start_over`]), then the engine thread takes its engine. Edits
    /// accepted before it are applied before it; those after, on it.
    fn load(&mut self, upload: Upload) -> Result<Accepted, ProtocolError> {
        let Upload {
            engine,
            glb,
            origin_name,
            served,
        } = upload;
        if let Some(EditJournal::Nats(_)) = &self.journal {
            return Err(ProtocolError::new(
                ErrorCode::InvalidEdit,
                "this server's journal is in NATS, which cannot start over from an uploaded \
                 scene yet; nothing changed (start a server on the scene file with its own log)"
                    .to_string(),
            ));
        }
        if let Some(EditJournal::File(j)) = &self.journal {
            let dir = j
                .path()
                .parent()
                .map(std::path::Path::to_path_buf)
                .unwrap_or_default();
            let origin = crate::journal::Origin {
                format: crate::journal::Origin::FORMAT.into(),
                scene: origin_name.clone(),
                scene_hash: crate::journal::fnv1a_hex(&glb),
                settings: engine.settings_and_backend().0.origin_text(),
            };
            let (journal, aside) = Journal::start_over(&dir, &origin, &glb).map_err(|e| {
                tracing::error!("journal: {e}");
                ProtocolError::new(
                    ErrorCode::Internal,
                    format!("the journal could not start over from the uploaded scene, nothing changed: {e}"),
                )
            })?;
            if let Some(a) = aside {
                tracing::warn!(
                    "scene {origin_name} uploaded; the journal before it was moved to {}",
                    a.display()
                );
            }
            self.journal = Some(EditJournal::File(journal));
        }
        self.scene = engine.scene().clone();
        let epoch = self.scene.current().epoch.0;
        self.shared.accepted_epoch.store(epoch, Relaxed);
        self.shared.journal_length.store(0, Relaxed);
        self.shared.metrics.command_queue.fetch_add(1, Relaxed);
        if self
            .engine
            .send(Command::Load {
                engine: Box::new(engine),
                served,
            })
            .is_err()
        {
            self.shared.metrics.command_queue.fetch_sub(1, Relaxed);
        }
        Ok(Accepted {
            epoch,
            journal_length: 0,
            created: Created::default(),
        })
    }

    /// Validates a batch on a copy of the scene, journals it, then makes it the gate's scene.
    /// All or none.
    fn admit(&mut self, edits: &[Edit], field: &'static str) -> Result<Accepted, ProtocolError> {
        let name = |i: usize, f: &str| {
            if field == "edit" {
                format!("edit.{f}")
            } else {
                format!("edits[{i}].{f}")
            }
        };
        if edits.len() > self.limits.max_batch_edits {
            return Err(ProtocolError::field(
                ErrorCode::LimitExceeded,
                field,
                format!(
                    "{} edits in one batch; the limit is {}",
                    edits.len(),
                    self.limits.max_batch_edits
                ),
            ));
        }
        for (i, e) in edits.iter().enumerate() {
            if let Edit::AddMesh { indices, .. } = e {
                if indices.len() / 3 > self.limits.max_mesh_triangles {
                    return Err(ProtocolError::field(
                        ErrorCode::LimitExceeded,
                        name(i, "indices"),
                        format!(
                            "{} triangles; this server takes meshes of at most {}",
                            indices.len() / 3,
                            self.limits.max_mesh_triangles
                        ),
                    ));
                }
            }
        }
        let before = self.scene.current().clone();
        let mut trial = self.scene.clone();
        for (i, e) in edits.iter().enumerate() {
            trial.apply(e).map_err(|err| {
                let code = if err.unknown_id {
                    ErrorCode::UnknownId
                } else {
                    ErrorCode::InvalidEdit
                };
                ProtocolError::field(code, name(i, &err.field), err.message)
            })?;
        }
        let mut journal_length = 0;
        if let Some(j) = &mut self.journal {
            let t = Instant::now();
            j.append(edits).map_err(|e| {
                tracing::error!("journal: {e}");
                self.shared.health.set_journal_failure(Some(e.to_string()));
                ProtocolError::new(
                    ErrorCode::Internal,
                    format!("the edit could not be journaled, nothing changed: {e}"),
                )
            })?;
            self.shared
                .metrics
                .journal_sync_seconds
                .observe(t.elapsed().as_secs_f64());
            self.shared.health.set_journal_failure(None);
            journal_length = j.len();
        }
        let created = created_ids(&before, trial.current());
        self.scene = trial;
        Ok(Accepted {
            epoch: self.scene.current().epoch.0,
            journal_length,
            created,
        })
    }
}

/// Ids present after an edit batch and not before.
fn created_ids(before: &SceneState, after: &SceneState) -> Created {
    fn new<K: Ord + Copy, V>(
        b: &std::collections::BTreeMap<K, V>,
        a: &std::collections::BTreeMap<K, V>,
        id: impl Fn(K) -> u32,
    ) -> Vec<u32> {
        a.keys()
            .filter(|k| !b.contains_key(k))
            .map(|k| id(*k))
            .collect()
    }
    Created {
        meshes: new(&before.meshes, &after.meshes, |k| k.0),
        materials: new(&before.materials, &after.materials, |k| k.0),
        objects: new(&before.objects, &after.objects, |k| k.0),
        lights: new(&before.lights, &after.lights, |k| k.0),
    }
}
