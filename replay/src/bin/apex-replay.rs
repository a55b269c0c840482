//! `apex-replay --run-dir DIR`: the prioritized replay server of a run, on its own.
//! Reads `DIR/config.toml` (`[prioritized]`, `[rate_limiter]`, `[persistence]`, `[transport]`,
//! `[metrics]`, `seed`) and `DIR/spec.json`; appends every transition it takes to the segments
//! in `DIR/replay/` as it goes (read back with `--resume`, also after a crash), serves until
//! SIGINT/SIGTERM, then closes its last segment and writes `DIR/replay-stats.json`.

use anyhow::{Context, Result, bail};
use apex_process::{self as process, RunArgs};
use apex_proto::{RunDir, RunId};
use apex_replay::join;
use apex_replay::server::{Server, ServerConfig};
use apex_telemetry::Metrics;
use apex_transport::TransportConfig;
use clap::Parser;
use std::sync::atomic::AtomicBool;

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

/// A run without `spec.json` whose env is served where its actors are (`ext:NAME`, every actor
/// on another host) takes the spec from the first actor that joins ([`join::await_spec`]);
/// `false`: stopped first. Any other run without one is refused (its launcher writes it).
fn spec_from_first_actor(dir: &std::path::Path, run: &RunId, stop: &AtomicBool) -> Result<bool> {
    let path = dir.join("config.toml");
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let config: toml::Table = text
        .parse()
        .with_context(|| format!("parsing {}", path.display()))?;
    let env = config
        .get("env_id")
        .and_then(|v| v.as_str())
        .unwrap_or_default();
    let transport: TransportConfig = match config.get("transport") {
        Some(t) => t.clone().try_into().context("[transport] of config.toml")?,
        None => TransportConfig::default(),
    };
    checked(&transport)?;
    if !env.starts_with("ext:") || transport.listen.is_empty() {
        bail!(
            "{}: missing (start the run with `apex train`, which writes it)",
            dir.join("spec.json").display()
        );
    }
    Ok(join::await_spec(run, &transport, dir, env, stop)?.is_some())
}

/// Refuses endpoints it cannot serve safely (plaintext beyond loopback without `insecure`),
/// as `apex train` does before it writes the config.
fn checked(transport: &TransportConfig) -> Result<()> {
    transport
        .validate()
        .map_err(|(key, why)| anyhow::anyhow!("{key} of config.toml: {why}"))
}

fn main() -> Result<()> {
    process::init_logging();
    let Args { run: args, resume } = Args::parse();
    let run_id = args.run_id()?;
    let stop = process::stop_flag()?;
    if !args.run_dir.join("spec.json").exists()
        && !spec_from_first_actor(&args.run_dir, &run_id, &stop)?
    {
        return Ok(());
    }
    let run = RunDir::open(&args.run_dir)?;
    let cfg = ServerConfig {
        prioritized: run.section("prioritized")?,
        rate_limiter: run.section("rate_limiter")?,
        persistence: run.section("persistence")?,
        transport: run.section("transport")?,
    };
    checked(&cfg.transport)?;
    let seed = run.integer("seed", 0)?;
    let metrics = Metrics::new();
    let (d, a) = (run.spec.obs_dim(), run.spec.act_dim());
    let mut server = Server::new(&run_id, &cfg, &run, seed, &metrics, resume)
        .context("starting the replay server")?;
    let _endpoint = args.serve(&metrics, &run.section("metrics")?, "replay", &run_id)?;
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
