//! `apex-learner --run-dir DIR`: the learner process of a distributed run. Reads its keys of
//! `DIR/config.toml` and `DIR/spec.json`; trains on the replay server's batches until the
//! replay has taken `total_steps` transitions or SIGINT/SIGTERM, then writes a final
//! checkpoint and `DIR/summary.json`.

use anyhow::{Context, Result};
use apex_learner::checkpoint::{self, TrainState};
use apex_learner::learner::EXIT_FINAL_CHECKPOINT;
use apex_learner::{Agent, Learner, LearnerConfig, TrainError};
use apex_process::{self as process, RunArgs};
use apex_proto::RunDir;
use apex_telemetry::Metrics;
use clap::Parser;
use std::io::Write;
use std::process::ExitCode;

#[derive(Parser, Debug)]
#[command(version, about = "The learner process of an apex run")]
struct Args {
    #[command(flatten)]
    run: RunArgs,
    /// Continue from DIR/checkpoint (networks, optimisers, counters).
    #[arg(long)]
    resume: bool,
}

fn main() -> ExitCode {
    process::init_logging();
    match learn(Args::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // Not `eprintln!`, which panics when stderr (the run's log file) cannot be written,
            // as on a full disk: the exit status would then say "panic", not what failed.
            let _ = writeln!(std::io::stderr(), "Error: {e:?}");
            match e.downcast_ref::<TrainError>() {
                Some(TrainError::FinalCheckpoint(_)) => ExitCode::from(EXIT_FINAL_CHECKPOINT),
                _ => ExitCode::FAILURE,
            }
        }
    }
}

fn learn(Args { run: args, resume }: Args) -> Result<()> {
    let run_id = args.run_id()?;
    let stop = process::stop_flag()?;
    let metrics = Metrics::new();
    let dir = RunDir::open(&args.run_dir)?;
    let cfg = LearnerConfig::from_file(&args.run_dir.join("config.toml"))?;
    cfg.validate_for(&dir.spec)?;
    let (d, a) = (dir.spec.obs_dim(), dir.spec.act_dim());
    let (agent, state) = if resume {
        let (_, restored) = checkpoint::restore_newest(&args.run_dir)
            .context("restoring the checkpoint")?
            .ok_or_else(|| TrainError::NoCheckpoint(args.run_dir.display().to_string()))?;
        (restored.agent, restored.state)
    } else {
        let device = apex_nets::device(cfg.device)?;
        (Agent::new(&cfg, d, a, device), TrainState::default())
    };
    let _endpoint = args.serve(&metrics, &dir.section("metrics")?, "learner", &run_id)?;
    let (mut replay, mut broadcast, progress) = apex_learner::remote::connect(
        &run_id,
        &dir.section("transport")?,
        d,
        a,
        cfg.batch_size,
        cfg.sample_prefetch,
        &metrics,
    )
    .context("connecting to the replay server")?;
    replay.resume_at(state.env_steps);
    let mut learner = Learner::new(cfg, &args.run_dir, agent, state, &metrics)?.on_status(progress);
    let summary = learner.run(&mut replay, &mut broadcast, &stop)?;
    tracing::info!(
        env_steps = summary.env_steps,
        grad_steps = summary.grad_steps,
        best = ?summary.best_eval_return,
        wall_s = format!("{:.1}", summary.wall_s),
        "learner done"
    );
    Ok(())
}
