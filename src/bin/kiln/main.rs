//! The `kiln` command line: parsing and dispatch. Each command lives in its own module; the
//! arguments they share are in [`args`].

mod args;
mod bake;
mod bench;
mod inspect;
mod replay;
mod scene;
mod serve;
mod worker;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "kiln",
    version,
    about = "Headless incremental lightmap baker for diffuse global illumination"
)]
struct Cli {
    /// Log lines (warnings, errors) on stderr as text or as one JSON object per line.
    #[arg(long, value_enum, default_value_t = LogFormat::Text, global = true)]
    log_format: LogFormat,
    #[command(subcommand)]
    command: Command,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
enum LogFormat {
    Text,
    Json,
}

#[derive(Subcommand)]
enum Command {
    Inspect(inspect::InspectArgs),
    Bake(bake::BakeArgs),
    Replay(replay::ReplayArgs),
    Serve(serve::ServeArgs),
    Worker(worker::WorkerArgs),
    /// Benchmarks that need the whole pipeline.
    Bench {
        #[command(subcommand)]
        command: bench::BenchCommand,
    },
    /// Scene utilities.
    Scene {
        #[command(subcommand)]
        command: scene::SceneCommand,
    },
}

/// Logs (`warn!`, `error!`: journal cut-offs, a paused engine) go to stderr at the level
/// `RUST_LOG` names (error, warn, info, debug, trace; warn when unset or not a level).
fn init_logging(format: LogFormat) {
    let level = std::env::var("RUST_LOG")
        .ok()
        .and_then(|v| v.trim().parse::<tracing::Level>().ok())
        .unwrap_or(tracing::Level::WARN);
    use std::io::IsTerminal;
    let builder = tracing_subscriber::fmt()
        .with_max_level(level)
        .with_writer(std::io::stderr);
    let _ = match format {
        LogFormat::Json => builder.json().try_init(),
        LogFormat::Text => builder
            .with_ansi(std::io::stderr().is_terminal())
            .try_init(),
    };
}

fn main() {
    // Mesa's Vulkan device-select layer connects to a Wayland or X display to pick a
    // default adapter, and prints `error: XDG_RUNTIME_DIR is invalid` where there is none.
    // kiln is headless and picks its adapter itself. Set before any thread starts.
    if std::env::var_os("NODEVICE_SELECT").is_none() {
        std::env::set_var("NODEVICE_SELECT", "1");
    }
    let matches = <Cli as clap::CommandFactory>::command().get_matches();
    let cli = match <Cli as clap::FromArgMatches>::from_arg_matches(&matches) {
        Ok(c) => c,
        Err(e) => e.exit(),
    };
    init_logging(cli.log_format);
    let sub = matches.subcommand().map(|(_, m)| m);
    let result = match cli.command {
        Command::Inspect(a) => inspect::run(a),
        Command::Bake(a) => bake::run(a, sub.expect("a subcommand was parsed")),
        Command::Replay(a) => replay::run(a, sub.expect("a subcommand was parsed")),
        Command::Serve(a) => serve::run(a),
        Command::Worker(a) => worker::run(a),
        Command::Bench { command } => bench::run(command),
        Command::Scene { command } => scene::run(command),
    };
    match result {
        Ok(code) => std::process::exit(code),
        Err(e) => {
            eprintln!("error: {e:#}");
            let code = if e.downcast_ref::<args::UsageError>().is_some() {
                args::EXIT_USAGE
            } else {
                1
            };
            std::process::exit(code);
        }
    }
}
