//! `apex`: train and evaluate OFENet + MLP-DenseNet SAC/TD3 agents.

use anyhow::{Context, Result, bail};
use apex_learner::checkpoint;
use apex_learner::{Algo, TrainConfig, Trainer};
use apex_nets::{Arch, DeviceChoice};
use clap::{Args, Parser, Subcommand};
use serde::de::{DeserializeOwned, IntoDeserializer, value::Error as DeError};
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "apex",
    version,
    about = "Ape-X training service for continuous control (OFENet + MLP-DenseNet SAC/TD3)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Train an agent. With no flags: SAC + OFENet + DenseNet on Pendulum-v1, distributed
    /// (Ape-X) over a replay server, a learner and actor processes on this host.
    Train(TrainArgs),
    /// Evaluate the checkpoint of a run directory with the greedy policy.
    Eval(EvalArgs),
    /// List the environments and their spaces.
    Envs,
    /// Benchmarks: `apex bench update` times one OFENet + SAC update.
    Bench(apex::bench::BenchArgs),
}

/// A config enum from its TOML spelling (`sac`, `densenet`, …): one spelling for files and flags.
fn parse_enum<T: DeserializeOwned>(s: &str) -> Result<T, String> {
    T::deserialize(IntoDeserializer::<DeError>::into_deserializer(s)).map_err(|e| e.to_string())
}

#[derive(Args)]
struct TrainArgs {
    /// gymnasium id; picks the embedded preset for that env unless --config is given.
    #[arg(long)]
    env: Option<String>,
    /// sac | td3
    #[arg(long, value_parser = parse_enum::<Algo>)]
    algo: Option<Algo>,
    /// Feed the agent raw observations instead of OFENet features.
    #[arg(long)]
    no_ofe: bool,
    /// Actor and critic connectivity: densenet | mlp | resnet | d2rl
    #[arg(long, value_parser = parse_enum::<Arch>)]
    arch: Option<Arch>,
    /// Actor and critic units per layer.
    #[arg(long)]
    units: Option<usize>,
    /// Actor and critic hidden layers.
    #[arg(long)]
    layers: Option<usize>,
    /// Total env steps.
    #[arg(long)]
    steps: Option<usize>,
    #[arg(long)]
    seed: Option<u64>,
    /// cpu | gpu (gpu needs a `--features gpu` build)
    #[arg(long, value_parser = parse_enum::<DeviceChoice>)]
    device: Option<DeviceChoice>,
    /// TOML run config, layered on the paper defaults (learner/src/config.rs).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Where config, metrics and checkpoint go (default: runs/<env>-<algo>-s<seed>-<time>).
    #[arg(long)]
    run_dir: Option<PathBuf>,
    /// Continue the run in this directory from its checkpoint (--steps may extend it), in the
    /// mode it ran in.
    #[arg(long, conflicts_with_all = ["env", "algo", "no_ofe", "arch", "units", "layers", "seed", "config", "run_dir", "device"])]
    resume: Option<PathBuf>,
    /// Actor processes of the distributed mode (default: the config's actors.count).
    #[arg(long, conflicts_with = "no_apex")]
    actors: Option<usize>,
    /// Environments per actor process (default: the config's actors.envs_per_actor).
    #[arg(long, conflicts_with = "no_apex")]
    envs_per_actor: Option<usize>,
    /// Train in this one process (the thesis' "w/o Ape-X" mode) instead of distributed.
    #[arg(long)]
    no_apex: bool,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
}

#[derive(Args)]
struct EvalArgs {
    #[arg(long)]
    run_dir: PathBuf,
    /// Episodes (default: the run's eval_episodes).
    #[arg(long)]
    episodes: Option<usize>,
    /// First episode seed (default: the run's evaluation seed).
    #[arg(long)]
    seed: Option<u64>,
}

fn resolve(args: &TrainArgs) -> Result<TrainConfig> {
    let mut cfg = match &args.config {
        Some(path) => TrainConfig::from_file(path)?,
        None => TrainConfig::preset(args.env.as_deref().unwrap_or("Pendulum-v1")),
    };
    if let Some(env) = &args.env {
        cfg.env_id = env.clone();
    }
    if let Some(algo) = args.algo {
        cfg.algo = algo;
    }
    if args.no_ofe {
        cfg.use_ofenet = false;
    }
    for torso in [&mut cfg.actor, &mut cfg.critic] {
        if let Some(arch) = args.arch {
            torso.arch = arch;
        }
        if let Some(u) = args.units {
            torso.units = u;
        }
        if let Some(l) = args.layers {
            torso.layers = l;
        }
    }
    if let Some(steps) = args.steps {
        cfg.total_steps = steps;
    }
    if let Some(seed) = args.seed {
        cfg.seed = seed;
    }
    if let Some(device) = args.device {
        cfg.device = device;
    }
    if let Some(n) = args.actors {
        cfg.actors.count = n;
    }
    if let Some(n) = args.envs_per_actor {
        cfg.actors.envs_per_actor = n;
    }
    cfg.validate()?;
    Ok(cfg)
}

fn default_run_dir(cfg: &TrainConfig) -> PathBuf {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let algo = format!("{:?}", cfg.algo).to_lowercase();
    PathBuf::from("runs").join(format!("{}-{algo}-s{}-{secs}", cfg.env_id, cfg.seed))
}

fn print_summary(s: &apex_learner::TrainSummary) {
    println!(
        "done: {} env steps, {} grad steps in {:.0} s; last eval return {}, best {}; run dir {}",
        s.env_steps,
        s.grad_steps,
        s.wall_s,
        s.last_eval_return.map_or("-".into(), |r| format!("{r:.1}")),
        s.best_eval_return.map_or("-".into(), |r| format!("{r:.1}")),
        s.run_dir.display()
    );
}

fn train(args: TrainArgs) -> Result<()> {
    let mut trainer = match &args.resume {
        Some(dir) if apex::launch::is_distributed(dir) => {
            print_summary(&apex::launch::resume(dir, args.steps, args.quiet)?);
            return Ok(());
        }
        Some(dir) => Trainer::resume(dir, args.steps)?,
        None => {
            let cfg = resolve(&args)?;
            let dir = args
                .run_dir
                .clone()
                .unwrap_or_else(|| default_run_dir(&cfg));
            if !args.no_apex {
                print_summary(&apex::launch::run(&cfg, &dir, args.quiet)?);
                return Ok(());
            }
            Trainer::new(cfg, &dir)?
        }
    };
    if !args.quiet {
        trainer = trainer.with_progress();
    }
    // Ctrl-C ends the run with an evaluation and a checkpoint, like a finished one.
    trainer = trainer.stop_on(apex_telemetry::process::stop_flag()?);
    print_summary(&trainer.run()?);
    Ok(())
}

fn eval(args: EvalArgs) -> Result<()> {
    let Some(dir) = checkpoint::find(&args.run_dir) else {
        bail!("{} has no checkpoint/", args.run_dir.display());
    };
    let restored =
        checkpoint::restore(&dir).with_context(|| format!("loading {}", dir.display()))?;
    let cfg = &restored.cfg;
    let episodes = args.episodes.unwrap_or(cfg.eval_episodes);
    if episodes == 0 {
        bail!("--episodes must be positive");
    }
    let seed = args.seed.unwrap_or(cfg.eval_seed());
    let id = cfg.env_id.clone();
    let r = apex_actor::evaluate(
        &restored.agent.policy(),
        || apex_envs::make(&id),
        episodes,
        seed,
    )?;
    println!(
        "{} {:?}: mean return {:.1} ± {:.1} over {} episodes (checkpoint at {} env steps, probe verified)",
        cfg.env_id,
        cfg.algo,
        r.mean,
        r.std,
        r.returns.len(),
        restored.state.env_steps
    );
    Ok(())
}

fn envs() {
    println!(
        "{:<26} {:>5} {:>5} {:>10}  {:<8} available",
        "id", "obs", "act", "time limit", "physics"
    );
    for e in apex_envs::registry::ENTRIES {
        let available = match e.make() {
            Ok(_) => "yes".to_string(),
            Err(err) => format!("no: {err}"),
        };
        let physics = match e.backend {
            apex_envs::registry::Backend::Classic => "classic",
            apex_envs::registry::Backend::Mujoco => "mujoco",
            apex_envs::registry::Backend::Rapier => "rapier",
        };
        println!(
            "{:<26} {:>5} {:>5} {:>10}  {:<8} {available}",
            e.id, e.obs_dim, e.act_dim, e.max_episode_steps, physics
        );
    }
}

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().command {
        Command::Train(a) => train(a),
        Command::Eval(a) => eval(a),
        Command::Envs => {
            envs();
            Ok(())
        }
        Command::Bench(a) => apex::bench::run(a),
    }
}
