//! `kiln worker`: one shard of a bake, following a server's journal in NATS.

use crate::args::Device;
use anyhow::Result;
use clap::Args;
use kiln::atlas::shard::Shard;
use kiln::engine::StepBudget;

/// Bake one shard of the tiles of a server's scene, following its journal in NATS
/// (`kiln serve --nats`), and publish them on the bus (see docs/architecture.md, "Sharding")
#[derive(Args)]
pub struct WorkerArgs {
    /// NATS server (nats://host:port) holding the server's journal.
    #[arg(long)]
    nats: String,
    /// The journal's name in NATS (the server's --nats-log).
    #[arg(long)]
    nats_log: String,
    /// This worker's shard: I/N, the I-th (from 0) of N.
    #[arg(long, value_parser = parse_shard, required_unless_present = "shards", conflicts_with = "shards")]
    shard: Option<Shard>,
    /// Take the first free shard of N through a lease that expires when this worker dies
    /// (a waiting worker then takes it over).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..))]
    shards: Option<u32>,
    /// A lease's time (seconds): a dead worker's shard is taken over after at most this
    /// long; a step must take less than a third of it.
    #[arg(long, default_value_t = 10.0, requires = "shards")]
    lease_seconds: f64,
    /// Which device accumulates.
    #[arg(long, value_enum, default_value_t = Device::Auto)]
    device: Device,
    /// Serve `/healthz` and `/metrics` here (prints `listening on http://ADDR`).
    #[arg(long)]
    listen: Option<std::net::SocketAddr>,
    /// Write the shard's converged sums to the object store at most this often (seconds;
    /// 0: never), for a worker that takes the shard over to start from.
    #[arg(long, default_value_t = 30.0)]
    snapshot_seconds: f64,
    /// Texel-light updates per step.
    #[arg(long, default_value_t = StepBudget::default().updates)]
    step_updates: usize,
}

fn parse_shard(s: &str) -> Result<Shard, String> {
    let (i, n) = s
        .split_once('/')
        .ok_or_else(|| format!("{s}: a shard is I/N, e.g. 0/3"))?;
    let parse = |v: &str| {
        v.parse::<u32>()
            .map_err(|_| format!("{s}: a shard is I/N with whole numbers"))
    };
    Shard::new(parse(i)?, parse(n)?)
}

pub fn run(a: WorkerArgs) -> Result<i32> {
    if !(a.snapshot_seconds.is_finite() && a.snapshot_seconds >= 0.0) {
        anyhow::bail!("--snapshot-seconds: a number of seconds, 0 or more");
    }
    let backend = a.device.open()?;
    let options = kiln::sharding::worker::WorkerOptions {
        url: a.nats,
        key: a.nats_log,
        shard: match (a.shard, a.shards) {
            (Some(s), _) => kiln::sharding::worker::Assignment::Fixed(s),
            (None, Some(count)) => {
                if !(a.lease_seconds.is_finite() && a.lease_seconds >= 0.5) {
                    anyhow::bail!("--lease-seconds: at least 0.5");
                }
                kiln::sharding::worker::Assignment::Leased {
                    count,
                    ttl: std::time::Duration::from_secs_f64(a.lease_seconds),
                }
            }
            (None, None) => unreachable!("clap requires --shard or --shards"),
        },
        backend,
        budget: StepBudget {
            updates: a.step_updates,
            ..StepBudget::default()
        },
        snapshot_every: (a.snapshot_seconds > 0.0)
            .then(|| std::time::Duration::from_secs_f64(a.snapshot_seconds)),
        state: Default::default(),
    };
    let runtime = tokio::runtime::Runtime::new()?;
    let state = options.state.clone();
    runtime.block_on(async move {
        if let Some(addr) = a.listen {
            let listener = tokio::net::TcpListener::bind(addr).await?;
            println!("listening on http://{}", listener.local_addr()?);
            use std::io::Write;
            std::io::stdout().flush()?;
            tokio::spawn(kiln::sharding::health::serve(listener, state));
        }
        let stop = async {
            let _ = tokio::signal::ctrl_c().await;
        };
        kiln::sharding::worker::run(options, stop).await?;
        Ok::<_, anyhow::Error>(())
    })?;
    Ok(0)
}
