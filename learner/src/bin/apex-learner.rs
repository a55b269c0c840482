//! `apex-learner --run-dir DIR`: the learner process of a distributed run. Reads the whole
//! `DIR/config.toml`; trains until the replay has taken `total_steps` transitions or
//! SIGINT/SIGTERM, then writes a final checkpoint and `DIR/summary.json`.

use anyhow::{Context, Result};
use apex_learner::apex::ApexLearner;
use apex_telemetry::Metrics;
use apex_telemetry::process::{self, RunArgs};
use clap::Parser;

#[derive(Parser, Debug)]
#[command(version, about = "The learner process of an apex run")]
struct Args {
    #[command(flatten)]
    run: RunArgs,
    /// Continue from DIR/checkpoint (networks, optimisers, counters).
    #[arg(long)]
    resume: bool,
}

fn main() -> Result<()> {
    process::init_logging();
    let Args { run: args, resume } = Args::parse();
    let run_id = args.run_id()?;
    let stop = process::stop_flag()?;
    let metrics = Metrics::new();
    let mut learner = ApexLearner::new(&args.run_dir, &run_id, &metrics, resume)
        .context("starting the learner")?;
    args.serve(&metrics, &learner.config().metrics, "learner")?;
    let summary = learner.run(&stop)?;
    tracing::info!(
        env_steps = summary.env_steps,
        grad_steps = summary.grad_steps,
        best = ?summary.best_eval_return,
        wall_s = format!("{:.1}", summary.wall_s),
        "learner done"
    );
    Ok(())
}
