//! `kiln serve`: the bake server.

use crate::args::{SceneArgs, SettingsArgs, StepArgs};
use anyhow::{Context, Result};
use clap::Args;
use kiln::server::protocol::Limits;
use kiln::server::{worker::Pacing, ServeOptions};
use std::path::PathBuf;

/// Run the bake server: the scene and its incremental GI state behind a websocket (edits
/// in, lightmap tile deltas and error estimates out), with the web viewer at `/`.
#[derive(Args)]
pub struct ServeArgs {
    #[command(flatten)]
    scene: SceneArgs,
    #[command(flatten)]
    settings: SettingsArgs,
    #[command(flatten)]
    steps: StepArgs,
    /// Address to listen on (loopback by default; anything else exposes the server).
    #[arg(long, default_value = "127.0.0.1:7878")]
    listen: std::net::SocketAddr,
    /// Journal directory: every accepted edit is appended and fsynced before its ack; a
    /// server restarted on it restores the scene, and `kiln replay DIR` replays it.
    #[arg(long, conflicts_with = "nats")]
    journal: Option<PathBuf>,
    /// NATS server (nats://host:port) whose JetStream keeps the journal instead of a
    /// directory: each accepted edit is acknowledged by the stream before its ack, and a
    /// server restarted on the same log restores it.
    #[arg(long)]
    nats: Option<String>,
    /// The log's name in NATS (letters, digits, '-', '_'; default: from the scene's name).
    #[arg(long, requires = "nats")]
    nats_log: Option<String>,
    /// A sharded bake: this server accumulates no tile and serves those the N `kiln worker
    /// --shard I/N` processes following its journal publish (needs --nats).
    #[arg(long, requires = "nats", value_parser = clap::value_parser!(u32).range(1..))]
    shards: Option<u32>,
    /// Directory that asset names (IES/LDT profiles) resolve in; nothing outside it is read.
    #[arg(long)]
    assets: Option<PathBuf>,
    /// File holding the editors' bearer token; without it one is generated and printed.
    #[arg(long)]
    token_file: Option<PathBuf>,
    /// Largest websocket message (bytes).
    #[arg(long, default_value_t = Limits::default().max_message_bytes)]
    max_message_bytes: usize,
    /// Messages per second per connection (bursts of twice that).
    #[arg(long, default_value_t = Limits::default().messages_per_second,
          value_parser = clap::value_parser!(u32).range(1..))]
    rate: u32,
    /// Origins whose web apps may read the HTTP endpoints (CORS), e.g.
    /// `https://viewer.example`; repeat for several. `*` (the default) allows any, `none`
    /// none.
    #[arg(long = "cors-origin")]
    cors_origin: Vec<String>,
    /// Largest GLB an editor may upload with `PUT /scene` (bytes).
    #[arg(long, default_value_t = Limits::default().max_scene_bytes)]
    max_scene_bytes: usize,
    /// Largest mesh an edit may add (triangles).
    #[arg(long, default_value_t = Limits::default().max_mesh_triangles)]
    max_mesh_triangles: usize,
    /// Fault injection for tests of the health checks: engine steps fail after this many.
    #[arg(long, hide = true)]
    fail_engine_after_steps: Option<u64>,
}

pub fn run(a: ServeArgs) -> Result<i32> {
    // A journal that starts from an uploaded scene restores that scene, from its own copy.
    let uploaded = a
        .journal
        .as_deref()
        .and_then(|dir| kiln::journal::uploaded_origin(dir).map(|o| (dir, o)));
    let loaded = match uploaded {
        Some((dir, origin)) => {
            let file = dir.join(kiln::journal::SCENE_FILE);
            let mut loaded = crate::args::load_file(&file)?;
            if loaded.hash != origin.scene_hash {
                anyhow::bail!(
                    "{} is not the scene the journal starts from ({}: its bytes differ)",
                    file.display(),
                    origin.scene
                );
            }
            if a.scene.given() {
                eprintln!(
                    "note: the journal starts from the uploaded scene {}; serving it, not the scene given",
                    origin.scene
                );
            }
            loaded.origin_name = origin.scene;
            loaded
        }
        None => a.scene.load()?,
    };
    for w in &loaded.warnings {
        eprintln!("warning: {w}");
    }
    let mut settings = a.settings.bake_settings();
    settings.accumulate.contribution_cache_mib = a.steps.contribution_cache_mib;
    let is_glb = loaded.bytes.starts_with(b"glTF");
    let mut options = ServeOptions::new(loaded.scene, &loaded.origin_name, settings);
    options.scene_hash = loaded.hash;
    // A .gltf may reference files beside it: only a GLB is whole on its own.
    options.scene_glb = is_glb.then_some(loaded.bytes);
    options.backend = a.settings.device.open()?;
    options.listen = a.listen;
    options.journal = a.journal;
    options.shards = a.shards;
    options.nats = a.nats.map(|url| kiln::server::NatsLog {
        url,
        key: a.nats_log,
    });
    options.assets = a.assets;
    options.limits = Limits {
        max_message_bytes: a.max_message_bytes,
        messages_per_second: a.rate,
        max_mesh_triangles: a.max_mesh_triangles,
        max_scene_bytes: a.max_scene_bytes,
        ..Default::default()
    };
    options.pacing = Pacing {
        paused: false,
        step_paths: a.steps.step_paths,
        step_updates: a.steps.step_updates,
        seamless: !a.steps.direct_transitions,
    };
    options.fail_engine_after_steps = a.fail_engine_after_steps;
    options.cors =
        kiln::server::http::CorsOrigins::parse(&a.cors_origin).map_err(crate::args::UsageError)?;
    if let Some(f) = &a.token_file {
        let t = std::fs::read_to_string(f).with_context(|| format!("reading {}", f.display()))?;
        options.token = Some(t.trim().to_string());
    }
    let from_file = options.token.is_some();
    let name = loaded.origin_name;
    let runtime = tokio::runtime::Runtime::new()?;
    runtime.block_on(async move {
        eprintln!("baking {name} (the server listens once the engine is built)...");
        let running = kiln::server::start(options).await?;
        if running.restored_edits > 0 {
            eprintln!("restored {} edits from the journal", running.restored_edits);
        }
        if !from_file {
            eprintln!("editor token: {}", running.token);
        }
        // Tests and scripts read this line for the port.
        println!("listening on http://{}", running.addr);
        eprintln!(
            "viewer: http://{}/  websocket: ws://{}/ws",
            running.addr, running.addr
        );
        use std::io::Write;
        let _ = std::io::stdout().flush();
        // Interrupt or terminate (as docker stop sends) stop it; acked edits are already
        // on disk, so even a kill loses nothing acknowledged.
        tokio::select! {
            _ = tokio::signal::ctrl_c() => {}
            _ = terminated()? => {}
        }
        eprintln!("stopping");
        running.stop().await;
        Ok::<_, anyhow::Error>(0)
    })
}

/// Waits for SIGTERM (Unix); elsewhere only the interrupt stops the server.
#[cfg(unix)]
fn terminated() -> std::io::Result<impl std::future::Future<Output = ()>> {
    let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())?;
    Ok(async move {
        term.recv().await;
    })
}

#[cfg(not(unix))]
fn terminated() -> std::io::Result<impl std::future::Future<Output = ()>> {
    Ok(std::future::pending::<()>())
}
