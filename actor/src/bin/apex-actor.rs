//! `apex-actor --run-dir DIR --actor-id I`: one actor process of a run. Reads `[actors]`,
//! `[transport]`, `env_id`, `algo` and `seed` from `DIR/config.toml`; acts until SIGINT/SIGTERM.

use anyhow::{Context, Result};
use apex_actor::ActorProcess;
use apex_proto::{RunDir, RunId};
use apex_telemetry::{Metrics, process};
use clap::Parser;
use std::path::PathBuf;
use std::time::Duration;

#[derive(Parser, Debug)]
#[command(version, about = "An actor process of an apex run")]
struct Args {
    /// Run directory holding config.toml and spec.json.
    #[arg(long)]
    run_dir: PathBuf,
    /// Run id: every process of the run must use the same (default: the run directory's name).
    #[arg(long)]
    run_id: Option<String>,
    /// This actor's index, 0-based.
    #[arg(long)]
    actor_id: u32,
    /// Restarts of this actor so far (the launcher counts them; it changes the seed).
    #[arg(long, default_value_t = 0)]
    incarnation: u64,
    /// Port of /metrics on 127.0.0.1 (0 = pick a free one, written to DIR/endpoints/).
    #[arg(long, default_value_t = 0)]
    metrics_port: u16,
    /// Seconds to wait for the replay server.
    #[arg(long, default_value_t = 60)]
    connect_timeout: u64,
}

fn main() -> Result<()> {
    process::init_logging();
    let args = Args::parse();
    let run = RunDir::open(&args.run_dir)?;
    let run_id = match &args.run_id {
        Some(id) => RunId::new(id)?,
        None => RunId::of_dir(&args.run_dir),
    };
    let stop = process::stop_flag()?;
    let metrics = Metrics::new();
    let role = format!("actor-{}", args.actor_id);
    process::serve_metrics(&metrics, &args.run_dir, &role, args.metrics_port)?;
    let mut actor = ActorProcess::new(
        &run,
        &run_id,
        args.actor_id,
        args.incarnation,
        &metrics,
        Duration::from_secs(args.connect_timeout),
    )
    .context("starting the actor")?;
    actor.run(&stop)?;
    Ok(())
}
