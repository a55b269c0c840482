//! One actor process of a run; acts until SIGINT/SIGTERM or until the run ends.
//!
//! - On the run's host (`apex train` starts these): `apex-actor --run-dir DIR --actor-id I`.
//!   Reads `[actors]`, `[transport]`, `[metrics]`, `algo`, `seed` and the policy's networks
//!   (`use_ofenet`, `[ofenet]`, `[actor]`) from `DIR/config.toml`, the env from `DIR/spec.json`.
//! - On another host: `apex-actor --connect tcp/LEARNER:7447 --run-id ID`. Needs no copy of
//!   the run: it asks the run's replay for both files, waits (with backoff, saying so) while
//!   the run is not up yet, and exits with the reason and status 78 ([`REFUSED`]) if the run
//!   refuses it.
//! - Several actors on one other host: one `apex-actor --connect … --relay` downloads each
//!   policy once for the host, and each actor started with `--via-relay` takes it from there.

use anyhow::{Context, Result, bail};
use apex_actor::{ActorError, ActorProcess};
use apex_process::{self as process, RunArgs};
use apex_proto::{RunDir, RunId};
use apex_telemetry::Metrics;
use apex_transport::{TlsFiles, TransportConfig, secured};
use clap::Parser;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

#[derive(Parser, Debug)]
#[command(version, about = "An actor process of an apex run")]
struct Args {
    /// The run's directory (an actor on the run's host). With --connect: a local directory
    /// for this actor's files (its metrics endpoint), created if missing.
    #[arg(long)]
    run_dir: Option<PathBuf>,
    /// Run id: the run's own (printed by `apex train` and written to its run directory).
    #[arg(long)]
    run_id: Option<String>,
    /// Port of /metrics on 127.0.0.1 (default: from [metrics] of the config; 0 = a free one).
    #[arg(long)]
    metrics_port: Option<u16>,
    /// With --connect: also write this actor's Prometheus target group to
    /// DIR/<run-id>-<dir-name>-<actor|relay>.json, the directory a `file_sd` glob of this host
    /// reads.
    #[arg(long, requires = "connect")]
    file_sd_dir: Option<PathBuf>,
    /// zenoh endpoint(s) of a run on another host, e.g. tcp/192.168.1.10:7447 (repeatable):
    /// act for that run instead of one in --run-dir.
    #[arg(long, requires = "run_id")]
    connect: Vec<String>,
    /// With --connect to a tls/ or quic/ endpoint: the run's CA certificate, and this actor's
    /// certificate and key (`apex certs issue NAME` on the machine with the CA).
    #[arg(long, requires_all = ["connect", "cert", "key"])]
    ca: Option<PathBuf>,
    #[arg(long, requires = "ca")]
    cert: Option<PathBuf>,
    #[arg(long, requires = "ca")]
    key: Option<PathBuf>,
    /// With --connect: do not act; download each new policy once for this host's actors
    /// started with --via-relay (exits 0 when the run ends).
    #[arg(long, requires = "connect")]
    relay: bool,
    /// With --connect: take the weights from this host's relay (`apex-actor --relay`) instead
    /// of downloading them; acts at random until the relay has them.
    #[arg(long, requires = "connect", conflicts_with = "relay")]
    via_relay: bool,
    /// With --connect: allow a plaintext tcp/ endpoint beyond loopback (anyone on that
    /// network could read the run's traffic or pose as its replay).
    #[arg(long, requires = "connect")]
    insecure: bool,
    /// With --connect: a zenoh config file (JSON5) for what apex leaves at zenoh's defaults.
    #[arg(long, requires = "connect")]
    zenoh_config: Option<PathBuf>,
    /// With --connect: the env this actor steps, `ext:NAME`: the envs of a server of NAME on
    /// this host (`apexrl.serve`). A run of that env started without one (`apex train --env
    /// ext:NAME --actors 0 --listen …`) takes the env's spec from the first actor that joins.
    /// Without it: the run's own env, built here.
    #[arg(long, requires = "connect", conflicts_with = "relay")]
    env: Option<String>,
    /// This actor's id. On the run's host: its index, 0-based (required). With --connect:
    /// distinct per remote actor of the run (default: from this host's name and the pid).
    #[arg(long)]
    actor_id: Option<u32>,
    /// Restarts of this actor so far (the launcher counts them; it changes the seed).
    #[arg(long, default_value_t = 0)]
    incarnation: u64,
    /// Seconds to wait for the replay server (on the run's host).
    #[arg(long, default_value_t = 60)]
    connect_timeout: u64,
}

/// The exit status of an actor the run refused (its version, env or certificate; sysexits'
/// `EX_CONFIG`): a supervisor should not start it again unchanged
/// (`RestartPreventExitStatus=78` in `deploy/systemd/apex-remote-actor@.service`).
const REFUSED: u8 = 78;

fn main() -> Result<ExitCode> {
    process::init_logging();
    let args = Args::parse();
    let stop = process::stop_flag()?;
    let metrics = Metrics::new();
    if !args.connect.is_empty() {
        return match remote(args, &metrics, &stop) {
            Err(e) if refused(&e) => {
                eprintln!("Error: {e:?}");
                Ok(ExitCode::from(REFUSED))
            }
            r => r.map(|()| ExitCode::SUCCESS),
        };
    }
    let (Some(dir), Some(id)) = (&args.run_dir, args.actor_id) else {
        bail!(
            "give --run-dir and --actor-id (an actor on the run's host) or --connect and --run-id"
        );
    };
    let run_args = RunArgs {
        run_dir: dir.clone(),
        run_id: args.run_id.clone(),
        metrics_port: args.metrics_port,
    };
    let run = RunDir::open(dir)?;
    let run_id = run_args.run_id()?;
    let role = format!("actor-{id}");
    let _endpoint = run_args.serve(&metrics, &run.section("metrics")?, &role, &run_id)?;
    let mut actor = ActorProcess::new(
        &run,
        &run_id,
        (id, args.incarnation),
        &metrics,
        Duration::from_secs(args.connect_timeout),
        &stop,
    )
    .context("starting the actor")?;
    actor.run(&stop)?;
    write_summary(dir, &actor)?;
    Ok(ExitCode::SUCCESS)
}

/// Every error of joining and acting is an [`ActorError`], which carries the rule.
fn refused(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.downcast_ref::<ActorError>()
            .is_some_and(ActorError::is_refusal)
    })
}

/// `<dir>/actor-<id>.json`: what became of the actor's transitions.
fn write_summary(dir: &std::path::Path, actor: &ActorProcess) -> Result<()> {
    let s = actor.summary();
    let path = dir.join(format!("actor-{}.json", s.actor));
    apex_proto::write_atomic(&path, serde_json::to_string_pretty(&s)?.as_bytes())
        .with_context(|| format!("writing {}", path.display()))?;
    tracing::info!(summary = ?s, "actor done");
    Ok(())
}

fn remote(
    args: Args,
    metrics: &Metrics,
    stop: &std::sync::Arc<std::sync::atomic::AtomicBool>,
) -> Result<()> {
    let run_id = RunId::new(args.run_id.as_deref().unwrap_or_default())?;
    let id = args.actor_id.unwrap_or_else(|| {
        let host = apex_proto::wire::hostname();
        // The high bit keeps default ids clear of the run's own actors (0, 1, …).
        (apex_proto::fnv1a(format!("{host}/{}", std::process::id()).as_bytes()) as u32) | 1 << 31
    });
    let dir = args.run_dir.clone().unwrap_or_else(|| {
        std::env::temp_dir().join(format!("apex-actor-{}-{id}", run_id.as_str()))
    });
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let role = if args.relay { "relay" } else { "actor" };
    let port = args.metrics_port.unwrap_or(0);
    let sd = args.file_sd_dir.as_deref();
    let _endpoint = process::serve_metrics(metrics, &dir, role, &run_id, port, sd)?;
    let tls = match (&args.ca, &args.cert, &args.key) {
        (Some(ca), Some(cert), Some(key)) => Some(TlsFiles {
            ca: ca.clone(),
            cert: cert.clone(),
            key: key.clone(),
        }),
        _ => None,
    };
    if let (None, Some(e)) = (&tls, args.connect.iter().find(|e| secured(e))) {
        bail!("{e} needs --ca, --cert and --key (apex certs issue NAME makes them)");
    }
    let transport = TransportConfig {
        zenoh_config: args.zenoh_config.clone(),
        tls,
        insecure: args.insecure,
        ..TransportConfig::default()
    };
    transport
        .validate_connect(&args.connect)
        .map_err(|why| anyhow::anyhow!("--connect: {why}"))?;
    if args.relay {
        return apex_actor::relay::relay_weights(&args.connect, &transport, &run_id, metrics, stop)
            .context("relaying the run's weights");
    }
    let joined = ActorProcess::remote(
        &args.connect,
        &transport,
        &run_id,
        (id, args.env.as_deref()),
        args.via_relay,
        metrics,
        stop,
    )
    .context("joining the run")?;
    let Some(mut actor) = joined else {
        tracing::info!("stopped before the run answered");
        return Ok(());
    };
    actor.run(stop)?;
    write_summary(&dir, &actor)
}
