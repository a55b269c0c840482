//! `apex-replay --run-dir DIR`: the prioritized replay server of a run, on its own.
//! Reads `DIR/config.toml` (`[prioritized]`, `[rate_limiter]`, `[persistence]`, `[transport]`,
//! `[metrics]`, `seed`) and `DIR/spec.json`; appends every transition it takes to the segments
//! in `DIR/replay/` as it goes (read back with `--resume`, also after a crash), serves until
//! SIGINT/SIGTERM, then closes its last segment and writes `DIR/replay-stats.json`.

use anyhow::{Context, Result};
use apex_process::{self as process, RunArgs};
use apex_proto::RunDir;
use apex_replay::server::{Server, ServerConfig};
use apex_telemetry::Metrics;
use clap::Parser;

#[derive(Parser, Debug)]
#[command(version, about = "The prioritized replay server of an apex run")]
struct Args {
    #[command(flatten)]
    run: RunArgs,
    /// Rebuild the replay from the segments in DIR/replay/ (written as it ran, so also after
    /// a crash) instead of starting empty.
    #[arg(long)]
    resume: bool,
}

fn main() -> Result<()> {
    process::init_logging();
    let Args { run: args, resume } = Args::parse();
    let run = RunDir::open(&args.run_dir)?;
    let run_id = args.run_id()?;
    let cfg = ServerConfig {
        prioritized: run.section("prioritized")?,
        rate_limiter: run.section("rate_limiter")?,
        persistence: run.section("persistence")?,
        transport: run.section("transport")?,
    };
    let seed = run.integer("seed", 0)?;
    let stop = process::stop_flag()?;
    let metrics = Metrics::new();
    let (d, a) = (run.spec.obs_dim(), run.spec.act_dim());
    let mut server = Server::new(&run_id, &cfg, &run, seed, &metrics, resume)
        .context("starting the replay server")?;
    args.serve(&metrics, &run.section("metrics")?, "replay")?;
    tracing::info!(
        run = run_id.as_str(),
        obs_dim = d,
        act_dim = a,
        capacity = cfg.prioritized.capacity,
        "replay serving"
    );
    server.run(&stop)?;
    let stats = server.close();
    let path = args.run_dir.join("replay-stats.json");
    std::fs::write(&path, serde_json::to_string_pretty(&stats)?)
        .with_context(|| format!("writing {}", path.display()))?;
    tracing::info!(?stats, "replay stopped");
    Ok(())
}
