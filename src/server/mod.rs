//! `kiln serve`: the bake server. It holds the scene and the incremental GI state in an
//! [`Engine`] on its own thread ([`worker`]), takes edits over a websocket, journals them
//! before acknowledging ([`crate::journal`]), and streams lightmap tile deltas with error
//! estimates to subscribers ([`connection`]). The protocol is specified in `proto/`.
//!
//! Threads: one engine thread (which runs its steps on rayon), and a tokio runtime for HTTP
//! and websockets. They meet in two places only: a command channel into the engine thread
//! and the published state ([`published`]) out of it.

pub mod assets;
pub mod connection;
pub mod frame;
pub mod gate;
pub mod health;
pub mod http;
pub mod listen;
pub mod metrics;
pub mod probes;
pub mod protocol;
pub mod published;
pub mod viewer_files;
pub mod worker;

use crate::accumulate::Backend;
use crate::engine::Engine;
use crate::journal::{Journal, Origin};
use crate::scene::Scene;
use crate::settings::BakeSettings;
pub use listen::ConnectionLimits;
use protocol::{Limits, ProbePoint, ProbeSource};
use published::Published;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering::Relaxed};
use std::sync::{mpsc, Arc, RwLock};
use worker::{Command, Pacing, ProbeAnswer, Shared, Worker};

/// Everything `kiln serve` is started with.
pub struct ServeOptions {
    pub scene: Scene,
    /// How the scene was named (`demo:cornell`, `file:x.glb`), for the journal's origin.
    pub scene_name: String,
    pub scene_hash: String,
    /// The scene's GLB, kept beside a journal so that it replays on its own.
    pub scene_glb: Option<Vec<u8>>,
    pub settings: BakeSettings,
    pub backend: Backend,
    pub listen: SocketAddr,
    pub journal: Option<PathBuf>,
    /// The journal in NATS JetStream instead of a directory ([`crate::journal::nats`]).
    pub nats: Option<NatsLog>,
    /// A sharded bake of this many shards (with `nats`): this server accumulates nothing and
    /// serves the tiles `kiln worker`s publish ([`crate::sharding`]).
    pub shards: Option<u32>,
    pub assets: Option<PathBuf>,
    /// The editors' bearer token; generated when absent.
    pub token: Option<String>,
    pub limits: Limits,
    pub connections: ConnectionLimits,
    pub pacing: Pacing,
    /// Which other origins web apps may read the HTTP endpoints from (`--cors-origin`).
    pub cors: http::CorsOrigins,
    /// Fault injection for the health checks' tests: the engine's steps fail after this many
    /// (`kiln serve --fail-engine-after-steps`, hidden). `None` in service.
    pub fail_engine_after_steps: Option<u64>,
}

/// A journal in NATS: the server's URL and the log's name (the scene's by default,
/// [`crate::journal::nats::default_key`]).
#[derive(Clone, Debug)]
pub struct NatsLog {
    pub url: String,
    pub key: Option<String>,
}

impl ServeOptions {
    /// Options for a scene with defaults: loopback on an OS-chosen port, no journal.
    pub fn new(scene: Scene, scene_name: &str, settings: BakeSettings) -> ServeOptions {
        ServeOptions {
            scene,
            scene_name: scene_name.into(),
            scene_hash: String::new(),
            scene_glb: None,
            settings,
            backend: Backend::Cpu,
            listen: SocketAddr::from(([127, 0, 0, 1], 0)),
            journal: None,
            nats: None,
            shards: None,
            assets: None,
            token: None,
            limits: Limits::default(),
            connections: ConnectionLimits::default(),
            pacing: Pacing::default(),
            cors: http::CorsOrigins::Any,
            fail_engine_after_steps: None,
        }
    }
}

/// State every connection and handler shares.
pub struct App {
    pub shared: Arc<Shared>,
    commands: mpsc::Sender<Command>,
    edits: mpsc::Sender<gate::EditRequest>,
    pub token: String,
    pub limits: Limits,
    pub connections: ConnectionLimits,
    pub assets: Option<PathBuf>,
    pub probes: probes::Probes,
    pub probe_rates: probes::PointRates,
    /// When the server started (`process_start_time_seconds`).
    pub started: std::time::SystemTime,
    /// What an uploaded scene's engine is built with: the server's settings and device.
    pub bake: (BakeSettings, Backend),
    pub cors: http::CorsOrigins,
}

impl App {
    /// Queues a command for the engine thread (never blocks).
    pub fn command(&self, c: Command) {
        self.shared.metrics.command_queue.fetch_add(1, Relaxed);
        if self.commands.send(c).is_err() {
            self.shared.metrics.command_queue.fetch_sub(1, Relaxed);
        }
    }

    /// Sends an edit batch to the gate; the ack or error comes on the receiver.
    pub fn edit(
        &self,
        batch: gate::EditBatch,
        field: &'static str,
    ) -> tokio::sync::oneshot::Receiver<Result<gate::Accepted, protocol::ProtocolError>> {
        let (reply, rx) = tokio::sync::oneshot::channel();
        let _ = self.edits.send(gate::EditRequest {
            batch,
            field,
            reply,
        });
        rx
    }

    /// Probes illuminance at points ([`probes`]: taken on the engine thread, evaluated
    /// off it).
    pub async fn probe(
        &self,
        points: &[ProbePoint],
        source: ProbeSource,
    ) -> Result<ProbeAnswer, protocol::ProtocolError> {
        let points = points
            .iter()
            .map(|p| (glam::Vec3::from(p.position), glam::Vec3::from(p.normal)))
            .collect();
        probes::probe(self, points, source).await
    }
}

/// A running server.
pub struct Running {
    pub addr: SocketAddr,
    pub token: String,
    /// Edits restored from the journal at start.
    pub restored_edits: usize,
    pub app: Arc<App>,
    shutdown: tokio::sync::oneshot::Sender<()>,
    http: tokio::task::JoinHandle<()>,
    engine: Option<std::thread::JoinHandle<()>>,
}

impl Running {
    /// Stops accepting, ends the engine thread and waits for both.
    pub async fn stop(mut self) {
        let _ = self.shutdown.send(());
        // Open websockets would hold a graceful shutdown forever: give them a moment.
        let abort = self.http.abort_handle();
        if tokio::time::timeout(std::time::Duration::from_secs(2), &mut self.http)
            .await
            .is_err()
        {
            abort.abort();
        }
        self.app.command(Command::Shutdown);
        if let Some(t) = self.engine.take() {
            let _ = tokio::task::spawn_blocking(move || t.join()).await;
        }
    }

    /// Waits until the HTTP server ends (it ends only on [`Running::stop`] or an error).
    pub async fn wait(self) {
        let _ = self.http.await;
    }
}

/// What starting the server can fail with.
#[derive(Debug, thiserror::Error)]
pub enum StartError {
    /// The editors' token given is too short, or none could be generated.
    #[error("{0}")]
    Token(String),
    #[error(transparent)]
    Engine(#[from] crate::engine::EngineError),
    #[error(transparent)]
    Journal(#[from] crate::journal::JournalError),
    /// A journaled edit does not apply to the scene it was journaled on.
    #[error("journal line {line}: {error}")]
    Restore {
        line: usize,
        error: crate::scene::EditError,
    },
    #[error("binding {addr}: {source}")]
    Bind {
        addr: SocketAddr,
        #[source]
        source: std::io::Error,
    },
    /// A thread could not be started (or the engine's set-up task panicked).
    #[error("starting the {what}: {message}")]
    Thread { what: &'static str, message: String },
}

/// A random 128-bit token, as hex, from the OS.
fn generate_token() -> Result<String, StartError> {
    let mut b = [0u8; 16];
    getrandom::fill(&mut b).map_err(|e| {
        StartError::Token(format!(
            "no randomness for a token ({e}); give --token-file"
        ))
    })?;
    Ok(b.iter().map(|x| format!("{x:02x}")).collect())
}

/// Builds the engine (restoring the journal), binds and serves. Returns once listening.
pub async fn start(options: ServeOptions) -> Result<Running, StartError> {
    let token = match &options.token {
        Some(t) => {
            if t.len() < 16 {
                return Err(StartError::Token(
                    "the token must be at least 16 characters".into(),
                ));
            }
            t.clone()
        }
        None => generate_token()?,
    };
    let origin = Origin {
        format: Origin::FORMAT.into(),
        scene: options.scene_name.clone(),
        scene_hash: options.scene_hash.clone(),
        settings: options.settings.origin_text(),
    };
    let ServeOptions {
        scene,
        settings,
        backend,
        listen,
        journal: journal_dir,
        nats,
        shards,
        assets,
        limits,
        connections,
        pacing,
        scene_glb,
        fail_engine_after_steps,
        cors,
        ..
    } = options;
    let bake = (settings.clone(), backend.clone());
    if nats.is_some() && journal_dir.is_some() {
        return Err(StartError::Journal(crate::journal::JournalError::Damaged(
            "a server keeps its journal in a directory (--journal) or in NATS (--nats), not both"
                .into(),
        )));
    }
    if shards.is_some() && nats.is_none() {
        return Err(StartError::Journal(crate::journal::JournalError::Damaged(
            "a sharded bake (--shards) needs its journal in NATS (--nats), where the workers read it"
                .into(),
        )));
    }
    if shards == Some(0) {
        return Err(StartError::Journal(crate::journal::JournalError::Damaged(
            "--shards: at least 1".into(),
        )));
    }
    let nats_key = nats.as_ref().map_or_else(String::new, |n| {
        n.key
            .clone()
            .unwrap_or_else(|| crate::journal::nats::default_key(&origin))
    });
    // The log in NATS is opened here, on the runtime; its edits are replayed below.
    let nats_log = match &nats {
        Some(n) => {
            let key = nats_key.clone();
            let (j, log) = crate::journal::nats::NatsJournal::open(
                &n.url,
                &key,
                &origin,
                scene_glb.as_deref(),
            )
            .await?;
            Some((j, log))
        }
        None => None,
    };
    // Building the engine and replaying the journal is blocking work.
    let (engine, journal, restored) = tokio::task::spawn_blocking(move || {
        let mut engine = Engine::new(scene, settings, backend)?;
        if shards.is_some() {
            engine.restrict_to(crate::atlas::shard::Shard::NOTHING)?;
        }
        let mut journal = None;
        let mut restored = 0;
        // Every edit of the journal, in order, on the scene it was journaled on.
        let replay = |engine: &mut Engine, log: &crate::journal::EditLog| {
            for e in &log.edits {
                engine.apply(&e.edit).map_err(|error| StartError::Restore {
                    line: e.line,
                    error,
                })?;
            }
            Ok::<_, StartError>(log.edits.len())
        };
        if let Some((j, log)) = nats_log {
            restored = replay(&mut engine, &log)?;
            journal = Some(gate::EditJournal::Nats(j));
        }
        if let Some(dir) = &journal_dir {
            let (j, log, recovery) = Journal::open(dir, &origin)?;
            if let Some(bytes) = &scene_glb {
                Journal::keep_scene(dir, bytes)?;
            }
            for note in &recovery.notes {
                tracing::warn!("journal: {note}");
            }
            restored = replay(&mut engine, &log)?;
            journal = Some(gate::EditJournal::File(j));
        }
        Ok::<_, StartError>((engine, journal, restored))
    })
    .await
    .map_err(|e| StartError::Thread {
        what: "engine set-up",
        message: e.to_string(),
    })??;
    let atlas = Arc::new(engine.atlas().clone());
    let mut published = Published::new(engine.lightmap(), atlas, engine.scene().current().clone());
    let journal_length = journal.as_ref().map_or(0, gate::EditJournal::len);
    published.journal_length = journal_length;
    let (seq_tx, _) = tokio::sync::watch::channel(0u64);
    let shared = Arc::new(Shared {
        published: RwLock::new(published),
        seq: seq_tx,
        metrics: metrics::Metrics::default(),
        accepted_epoch: AtomicU64::new(engine.epoch().0),
        journal_length: AtomicU64::new(journal_length),
        health: health::Health::default(),
        paused: std::sync::atomic::AtomicBool::new(pacing.paused),
        shards: shards.map(|n| Arc::new(crate::sharding::front::Shards::new(n))),
    });
    let (commands, rx) = mpsc::channel();
    let gate = gate::Gate {
        scene: engine.scene().clone(),
        journal,
        limits,
        shared: shared.clone(),
        engine: commands.clone(),
    };
    let worker = Worker {
        engine,
        shared: shared.clone(),
        pacing,
        fail_after_steps: fail_engine_after_steps,
        published_atlas: 0,
        early_tiles: Vec::new(),
        shards_settled: false,
    };
    // A sharded bake's front takes its tiles from the workers on the bus.
    if let (Some(_), Some(n)) = (&shared.shards, &nats) {
        let (engine, url, shared) = (commands.clone(), n.url.clone(), shared.clone());
        let key = nats_key.clone();
        tokio::spawn(async move {
            if let Err(e) = crate::sharding::front::follow_workers(&url, &key, shared, engine).await
            {
                tracing::error!("sharded bake: following the workers failed: {e}");
            }
        });
    }
    let engine_thread = std::thread::Builder::new()
        .name("kiln-engine".into())
        .spawn(move || worker.run(rx))
        .map_err(|e| StartError::Thread {
            what: "engine thread",
            message: e.to_string(),
        })?;
    let (edits, edit_rx) = mpsc::channel();
    std::thread::Builder::new()
        .name("kiln-gate".into())
        .spawn(move || gate.run(edit_rx))
        .map_err(|e| StartError::Thread {
            what: "gate thread",
            message: e.to_string(),
        })?;
    let app = Arc::new(App {
        shared,
        commands,
        edits,
        token: token.clone(),
        limits,
        connections,
        assets,
        probes: probes::Probes::default(),
        probe_rates: probes::PointRates::default(),
        started: std::time::SystemTime::now(),
        bake,
        cors,
    });
    let listener = tokio::net::TcpListener::bind(listen)
        .await
        .map_err(|source| StartError::Bind {
            addr: listen,
            source,
        })?;
    let addr = listener.local_addr().map_err(|source| StartError::Bind {
        addr: listen,
        source,
    })?;
    let router = http::router(app.clone());
    let (shutdown, stop) = tokio::sync::oneshot::channel::<()>();
    let refused = app.shared.metrics.connections_refused.clone();
    let http = tokio::spawn(listen::serve(listener, router, connections, refused, stop));
    Ok(Running {
        addr,
        token,
        restored_edits: restored,
        app,
        shutdown,
        http,
        engine: Some(engine_thread),
    })
}
