//! `apex-actor --run-dir DIR --actor-id I`: one actor process of a run. Reads `[actors]`,
//! `[transport]`, `[metrics]`, `env_id`, `algo`, `seed` and the
//! policy's networks (`use_ofenet`, `[ofenet]`, `[actor]`) from `DIR/config.toml`; acts until
//! SIGINT/SIGTERM.

use anyhow::{Context, Result};
use apex_actor::ActorProcess;
use apex_process::{self as process, RunArgs};
use apex_proto::RunDir;
use apex_telemetry::Metrics;
use clap::Parser;
use std::time::Duration;

#[derive(Parser, Debug)]
#[command(version, about = "An actor process of an apex run")]
struct Args {
    #[command(flatten)]
    run: RunArgs,
    /// This actor's index, 0-based.
    #[arg(long)]
    actor_id: u32,
    /// Restarts of this actor so far (the launcher counts them; it changes the seed).
    #[arg(long, default_value_t = 0)]
    incarnation: u64,
    /// Seconds to wait for the replay server.
    #[arg(long, default_value_t = 60)]
    connect_timeout: u64,
}

fn main() -> Result<()> {
    process::init_logging();
    let args = Args::parse();
    let run = RunDir::open(&args.run.run_dir)?;
    let run_id = args.run.run_id()?;
    let stop = process::stop_flag()?;
    let metrics = Metrics::new();
    let role = format!("actor-{}", args.actor_id);
    args.run.serve(&metrics, &run.section("metrics")?, &role)?;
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
