//! `apex-replay --run-dir DIR`: the prioritized replay server of a run, on its own.
//! Reads `DIR/config.toml` (`[prioritized]`, `[rate_limiter]`, `[transport]`, `seed`) and
//! `DIR/spec.json`; serves until SIGINT/SIGTERM.

use anyhow::{Context, Result};
use apex_proto::{RunDir, RunId};
use apex_replay::server::{Server, ServerConfig};
use apex_telemetry::{Metrics, process};
use clap::Parser;
use std::path::PathBuf;

#[derive(Parser, Debug)]
#[command(version, about = "The prioritized replay server of an apex run")]
struct Args {
    /// Run directory holding config.toml and spec.json.
    #[arg(long)]
    run_dir: PathBuf,
    /// Run id: every process of the run must use the same (default: the run directory's name).
    #[arg(long)]
    run_id: Option<String>,
    /// Port of /metrics on 127.0.0.1 (0 = pick a free one, written to DIR/endpoints/replay.metrics).
    #[arg(long, default_value_t = 0)]
    metrics_port: u16,
}

fn main() -> Result<()> {
    process::init_logging();
    let args = Args::parse();
    let run = RunDir::open(&args.run_dir)?;
    let run_id = match &args.run_id {
        Some(id) => RunId::new(id)?,
        None => RunId::of_dir(&args.run_dir),
    };
    let cfg = ServerConfig {
        prioritized: run.section("prioritized")?,
        rate_limiter: run.section("rate_limiter")?,
        transport: run.section("transport")?,
    };
    let seed = run.integer("seed", 0)?;
    let stop = process::stop_flag()?;
    let metrics = Metrics::new();
    let (d, a) = (run.spec.obs_dim(), run.spec.act_dim());
    let mut server =
        Server::new(&run_id, &cfg, d, a, seed, &metrics).context("starting the replay server")?;
    process::serve_metrics(&metrics, &args.run_dir, "replay", args.metrics_port)?;
    tracing::info!(
        run = run_id.as_str(),
        obs_dim = d,
        act_dim = a,
        capacity = cfg.prioritized.capacity,
        "replay serving"
    );
    server.run(&stop)?;
    let stats = server.stats();
    let path = args.run_dir.join("replay-stats.json");
    std::fs::write(&path, serde_json::to_string_pretty(&stats)?)
        .with_context(|| format!("writing {}", path.display()))?;
    tracing::info!(?stats, "replay stopped");
    Ok(())
}
