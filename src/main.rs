//! `apex`: train and evaluate OFENet + MLP-DenseNet SAC/TD3 agents.

use anyhow::{Context, Result, bail};
use apex_learner::TrainSummary;
use apex_learner::checkpoint;
use apex_nets::{Arch, DeviceChoice};
use apex_proto::wire::Progress;
use apex_proto::{Algo, Mode};
use apex_run::{SingleRun, TrainConfig, launch, run_dir};
use clap::{Args, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use serde::de::{DeserializeOwned, IntoDeserializer, value::Error as DeError};
use std::io::Write;
use std::path::PathBuf;
use std::sync::OnceLock;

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
    /// Learning curves of runs (and of peers' JSON lines) as an SVG: return against
    /// wall-clock time and against env steps.
    Plot(apex::plot::PlotArgs),
    /// Certificates for actors on other hosts: `init` makes a CA, `issue NAME` a host's
    /// certificate and key signed by it (keys are written 0600; nothing is overwritten).
    #[command(subcommand)]
    Certs(CertsCommand),
}

#[derive(Subcommand)]
enum CertsCommand {
    /// Make the CA: DIR/ca.pem (copy it to every host) and DIR/ca.key (keep it here).
    Init {
        #[arg(long, default_value = "apex-certs")]
        dir: PathBuf,
    },
    /// Issue DIR/NAME.pem and DIR/NAME.key: for the learner's host, list with --host every
    /// address actors connect to; for a remote actor, its name is its identity.
    Issue {
        name: String,
        /// A DNS name or IP address this host is reached at (repeatable).
        #[arg(long = "host")]
        hosts: Vec<String>,
        #[arg(long, default_value = "apex-certs")]
        dir: PathBuf,
    },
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
    /// Wall-clock budget of the run, e.g. 20m or 1h30m (time_limit); when spent, the run ends
    /// as on Ctrl-C: a final evaluation, a checkpoint and the summary.
    #[arg(long, value_parser = humantime::parse_duration)]
    time: Option<std::time::Duration>,
    #[arg(long)]
    seed: Option<u64>,
    /// cpu | gpu (gpu needs a `--features gpu` build)
    #[arg(long, value_parser = parse_enum::<DeviceChoice>)]
    device: Option<DeviceChoice>,
    /// TOML run config, layered on the env's preset (run/src/config.rs).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Where config, metrics and checkpoint go (default: runs/<env>-<algo>-s<seed>-<time>).
    #[arg(long)]
    run_dir: Option<PathBuf>,
    /// Continue the run in this directory from its checkpoint (--steps and --time may extend
    /// it), in the mode it ran in.
    #[arg(long, conflicts_with_all = ["env", "algo", "no_ofe", "arch", "units", "layers", "seed", "config", "run_dir", "device"])]
    resume: Option<PathBuf>,
    /// Actor processes of the distributed mode (default: the config's actors.count).
    #[arg(long, conflicts_with = "no_apex")]
    actors: Option<usize>,
    /// Environments per actor process (default: the config's actors.envs_per_actor).
    #[arg(long, conflicts_with = "no_apex")]
    envs_per_actor: Option<usize>,
    /// zenoh endpoint for actors on other hosts, e.g. tcp/0.0.0.0:7447 (repeatable; the
    /// config's transport.listen). Remote actors join with `apex-actor --connect`.
    #[arg(long, conflicts_with = "no_apex")]
    listen: Vec<String>,
    /// The run's id, for actors started before it (transport.run_id; default: new each start).
    #[arg(long, conflicts_with = "no_apex")]
    run_id: Option<String>,
    /// Mutual TLS for tls/ endpoints (transport.tls): the CA certificate, and this host's
    /// certificate and key (`apex certs`).
    #[arg(long, requires_all = ["cert", "key"], conflicts_with = "no_apex")]
    ca: Option<PathBuf>,
    #[arg(long, requires = "ca")]
    cert: Option<PathBuf>,
    #[arg(long, requires = "ca")]
    key: Option<PathBuf>,
    /// Allow a plaintext endpoint beyond loopback (transport.insecure).
    #[arg(long, conflicts_with = "no_apex")]
    insecure: bool,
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
    let mode = if args.no_apex {
        Mode::Single
    } else {
        Mode::Apex
    };
    let cfg = apex_run::resolve(args.env.as_deref(), args.config.as_deref(), mode, |cfg| {
        let l = &mut cfg.learner;
        if let Some(algo) = args.algo {
            l.algo = algo;
        }
        if args.no_ofe {
            l.use_ofenet = false;
        }
        for torso in [&mut l.actor, &mut l.critic] {
            if let Some(arch) = args.arch {
                torso.arch = arch;
            }
            if let Some(u) = args.units {
                torso.units = u;
            }
            if let Some(n) = args.layers {
                torso.layers = n;
            }
        }
        if let Some(steps) = args.steps {
            l.total_steps = steps;
        }
        if args.time.is_some() {
            l.time_limit = args.time;
        }
        if let Some(seed) = args.seed {
            l.seed = seed;
        }
        if let Some(device) = args.device {
            l.device = device;
        }
        if let Some(n) = args.actors {
            cfg.actors.count = n;
        }
        if let Some(n) = args.envs_per_actor {
            cfg.actors.envs_per_actor = n;
        }
        if !args.listen.is_empty() {
            cfg.transport.listen = args.listen.clone();
        }
        if args.insecure {
            cfg.transport.insecure = true;
        }
        if let Some(id) = &args.run_id {
            cfg.transport.run_id = Some(id.clone());
        }
        if let (Some(ca), Some(cert), Some(key)) = (&args.ca, &args.cert, &args.key) {
            // Absolute: the run's processes read them from its config, from any directory.
            let abs = |p: &PathBuf| std::path::absolute(p).unwrap_or_else(|_| p.clone());
            cfg.transport.tls = Some(apex_transport::TlsFiles {
                ca: abs(ca),
                cert: abs(cert),
                key: abs(key),
            });
        }
    })?;
    Ok(cfg)
}

/// The progress bar of `apex train`; log lines are written around it.
static BAR: OnceLock<ProgressBar> = OnceLock::new();

/// stderr, with the progress bar lifted off for the length of each write.
struct AroundBar;

impl Write for AroundBar {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        match BAR.get() {
            Some(bar) => bar.suspend(|| std::io::stderr().write(buf)),
            None => std::io::stderr().write(buf),
        }
    }

    fn flush(&mut self) -> std::io::Result<()> {
        std::io::stderr().flush()
    }
}

/// Draws the bar for a run of `total` env steps; the returned closure moves it.
fn progress(total: u64, quiet: bool) -> impl FnMut(&Progress) + 'static {
    let bar = if quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(total)
    };
    let style = ProgressStyle::with_template(
        "{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} steps, ETA {eta} {msg}",
    )
    .unwrap_or_else(|_| ProgressStyle::default_bar());
    bar.set_style(style);
    let bar = BAR.get_or_init(|| bar).clone();
    move |s: &Progress| {
        bar.set_position(s.env_steps);
        let ret = s.last_eval_return.map_or("-".into(), |r| format!("{r:.1}"));
        bar.set_message(format!("{} grad steps, return {ret}", s.grad_steps));
    }
}

fn print_summary(s: &TrainSummary) {
    if let Some(bar) = BAR.get() {
        bar.finish_and_clear();
    }
    println!(
        "done: {} env steps, {} grad steps in {:.0} s; last eval return {}, best {}; run dir {}",
        s.env_steps,
        s.grad_steps,
        s.wall_s,
        s.last_eval_return.map_or("-".into(), |r| format!("{r:.1}")),
        s.best_eval_return.map_or("-".into(), |r| format!("{r:.1}")),
        s.run_dir.display()
    );
    if s.write_failures > 0 {
        eprintln!(
            "warning: {} periodic checkpoints or metrics lines could not be written (see the log); the final checkpoint was",
            s.write_failures
        );
    }
}

fn train(args: TrainArgs) -> Result<()> {
    let (cfg, dir, resumed) = match &args.resume {
        Some(dir) => {
            let (cfg, at) = run_dir::resumable(dir, args.steps, args.time)?;
            (cfg, dir.clone(), Some(at))
        }
        None => {
            let cfg = resolve(&args)?;
            let dir = args
                .run_dir
                .clone()
                .unwrap_or_else(|| run_dir::default_dir(&cfg));
            (cfg, dir, None)
        }
    };
    let status = progress(cfg.learner.total_steps as u64, args.quiet);
    let summary = match (cfg.mode, resumed) {
        (Mode::Apex, None) => launch::run(&cfg, &dir, status)?,
        (Mode::Apex, Some(at)) => launch::resume(&cfg, &dir, at, status)?,
        (Mode::Single, resumed) => {
            let run = if resumed.is_some() {
                SingleRun::resume(cfg, &dir)?
            } else {
                SingleRun::new(cfg, &dir)?
            };
            // Ctrl-C ends the run with an evaluation and a checkpoint, like a finished one.
            let stop = apex_process::stop_flag()?;
            run.on_status(status).run(&stop)?
        }
    };
    print_summary(&summary);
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
    let policy = restored.agent.policy();
    let r = apex_envs::evaluate(
        |obs| policy.act(obs, None),
        || apex_envs::make(&id),
        episodes,
        seed,
    )?;
    println!(
        "{} {}: mean return {:.1} ± {:.1} over {} episodes (checkpoint at {} env steps, probe verified)",
        cfg.env_id,
        cfg.algo.name(),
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
    apex_process::init_logging_to(|| AroundBar);
    match Cli::parse().command {
        Command::Train(a) => train(a),
        Command::Eval(a) => eval(a),
        Command::Envs => {
            envs();
            Ok(())
        }
        Command::Bench(a) => apex::bench::run(a),
        Command::Plot(a) => apex::plot::run(a),
        Command::Certs(CertsCommand::Init { dir }) => {
            let ca = apex_transport::certs::init(&dir)?;
            println!(
                "CA certificate {} (copy it to every host); its key stays in {}",
                ca.display(),
                dir.display()
            );
            Ok(())
        }
        Command::Certs(CertsCommand::Issue { name, hosts, dir }) => {
            let (cert, key) = apex_transport::certs::issue(&dir, &name, &hosts)?;
            println!(
                "{} and {} (mode 0600), signed by {}",
                cert.display(),
                key.display(),
                dir.join("ca.pem").display()
            );
            Ok(())
        }
    }
}
