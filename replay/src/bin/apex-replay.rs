//! `apex-replay --run-dir DIR`: the prioritized replay server of a run, on its own.
//! Reads `DIR/config.toml` (`[prioritized]`, `[rate_limiter]`, `[transport]`, `[metrics]`,
//! `seed`) and `DIR/spec.json`; serves until SIGINT/SIGTERM, then writes its data to
//! `DIR/replay.safetensors` (loaded again with `--resume`; without one it starts empty, and
//! says so) and `DIR/replay-stats.json`.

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
    /// Start from DIR/replay.safetensors, the snapshot the last run wrote when it stopped.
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
        transport: run.section("transport")?,
    };
    let seed = run.integer("seed", 0)?;
    let stop = process::stop_flag()?;
    let metrics = Metrics::new();
    let (d, a) = (run.spec.obs_dim(), run.spec.act_dim());
    let snapshot = args.run_dir.join("replay.safetensors");
    // A replay killed before it could write its snapshot has nothing to resume from: say so,
    // and serve what the actors send from now on.
    let from = match (resume, snapshot.exists()) {
        (true, true) => Some(snapshot.as_path()),
        (true, false) => {
            tracing::warn!(
                snapshot = %snapshot.display(),
                "no replay snapshot to resume from (the last replay did not stop cleanly): starting empty"
            );
            None
        }
        (false, _) => None,
    };
    let mut server = Server::new(&run_id, &cfg, &run, seed, &metrics, from)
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
    server
        .save(&snapshot)
        .with_context(|| format!("writing {}", snapshot.display()))?;
    let stats = server.stats();
    let path = args.run_dir.join("replay-stats.json");
    std::fs::write(&path, serde_json::to_string_pretty(&stats)?)
        .with_context(|| format!("writing {}", path.display()))?;
    tracing::info!(?stats, "replay stopped");
    Ok(())
}
