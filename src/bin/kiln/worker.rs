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
    #[arg(long, value_parser = parse_shard)]
    shard: Shard,
    /// Which device accumulates.
    #[arg(long, value_enum, default_value_t = Device::Auto)]
    device: Device,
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
    let backend = a.device.open()?;
    let options = kiln::sharding::worker::WorkerOptions {
        url: a.nats,
        key: a.nats_log,
        shard: a.shard,
        backend,
        budget: StepBudget {
            updates: a.step_updates,
            ..StepBudget::default()
        },
    };
    let runtime = tokio::runtime::Runtime::new()?;
    runtime.block_on(async move {
        let stop = async {
            let _ = tokio::signal::ctrl_c().await;
        };
        kiln::sharding::worker::run(options, stop).await
    })?;
    Ok(0)
}
