//! `apex-learner --run-dir DIR`: the learner process of a distributed run. Reads the whole
//! `DIR/config.toml`; trains until the replay has taken `total_steps` transitions or
//! SIGINT/SIGTERM, then writes a final checkpoint and `DIR/summary.json`.

use anyhow::{Context, Result};
use apex_learner::apex::ApexLearner;
use apex_proto::RunId;
use apex_telemetry::{Metrics, process};
use clap::Parser;
use std::path::PathBuf;

#[derive(Parser, Debug)]
#[command(version, about = "The learner process of an apex run")]
struct Args {
    /// Run directory holding config.toml.
    #[arg(long)]
    run_dir: PathBuf,
    /// Run id: every process of the run must use the same (default: the run directory's name).
    #[arg(long)]
    run_id: Option<String>,
    /// Port of /metrics on 127.0.0.1 (0 = pick a free one, written to DIR/endpoints/).
    #[arg(long, default_value_t = 0)]
    metrics_port: u16,
}

fn main() -> Result<()> {
    process::init_logging();
    let args = Args::parse();
    let run_id = match &args.run_id {
        Some(id) => RunId::new(id)?,
        None => RunId::of_dir(&args.run_dir),
    };
    let stop = process::stop_flag()?;
    let metrics = Metrics::new();
    process::serve_metrics(&metrics, &args.run_dir, "learner", args.metrics_port)?;
    let mut learner =
        ApexLearner::new(&args.run_dir, &run_id, &metrics).context("starting the learner")?;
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
