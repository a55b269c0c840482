//! `apex`: train and evaluate OFENet + MLP-DenseNet SAC/TD3 agents.

use anyhow::{Context, Result, bail};
use apex::cli::{CertsCommand, Cli, Command, EvalArgs, TrainArgs, resolve};
use apex_learner::TrainSummary;
use apex_learner::checkpoint;
use apex_proto::Mode;
use apex_proto::wire::Progress;
use apex_run::{SingleRun, launch, run_dir};
use clap::Parser;
use indicatif::{ProgressBar, ProgressStyle};
use std::io::Write;
use std::sync::OnceLock;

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
    let newest = checkpoint::restore_newest(&args.run_dir)
        .with_context(|| format!("loading the checkpoint of {}", args.run_dir.display()))?;
    let Some((_, restored)) = newest else {
        bail!("{} has no checkpoint/", args.run_dir.display());
    };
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

/// Whether `e` is a stop (Ctrl-C, SIGTERM) that came while the run waited to start.
fn stopped_before_the_run(e: &anyhow::Error) -> bool {
    matches!(
        e.downcast_ref::<run_dir::RunError>(),
        Some(run_dir::RunError::Env(apex_envs::EnvError::Stopped(_)))
    )
}

fn main() -> Result<()> {
    apex_process::init_logging_to(|| AroundBar);
    match Cli::parse().command {
        Command::Train(a) => train(a).or_else(|e| match stopped_before_the_run(&e) {
            // Ctrl-C while the run waited for its env's server: nothing was started.
            true => {
                tracing::info!("{e}: no run was started");
                std::process::exit(130)
            }
            false => Err(e),
        }),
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
        Command::Certs(CertsCommand::Issue {
            name,
            router,
            hosts,
            valid_for,
            dir,
        }) => {
            use apex_transport::certs::Holder;
            let holder = match router {
                true => Holder::Router { hosts },
                false => Holder::Actor,
            };
            let (cert, key) = apex_transport::certs::issue(&dir, &name, &holder, valid_for)?;
            println!(
                "{} and {} (mode 0600), signed by {}, valid for {valid_for}",
                cert.display(),
                key.display(),
                dir.join("ca.pem").display()
            );
            Ok(())
        }
        Command::Certs(CertsCommand::Request { name, dir }) => {
            let csr = apex_transport::certs::request(&dir, &name)?;
            println!(
                "{} (its key {} stays here): sign it where the CA key is (apex certs sign {name}.csr) and copy {name}.pem back",
                csr.display(),
                dir.join(format!("{name}.key")).display()
            );
            Ok(())
        }
        Command::Certs(CertsCommand::Sign {
            csr,
            renew,
            valid_for,
            dir,
        }) => {
            let (name, cert) = apex_transport::certs::sign(&dir, &csr, valid_for, renew)?;
            println!(
                "{} for {name}, valid for {valid_for}: copy it to {name}'s host, beside its key",
                cert.display()
            );
            Ok(())
        }
    }
}
