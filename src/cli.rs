//! The `apex` command line: its subcommands and flags, and how `train`'s flags layer onto the
//! run config (`resolve`). The binary only wires these to the crates that do the work.

use anyhow::Result;
use apex_nets::{Arch, DeviceChoice};
use apex_proto::{Algo, Mode};
use apex_run::TrainConfig;
use clap::{Args, Parser, Subcommand};
use serde::de::{DeserializeOwned, IntoDeserializer, value::Error as DeError};
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "apex",
    version,
    about = "Ape-X training service for continuous control (OFENet + MLP-DenseNet SAC/TD3)"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand)]
pub enum Command {
    /// Train an agent. With no flags: SAC + OFENet + DenseNet on Pendulum-v1, distributed
    /// (Ape-X) over a replay server, a learner and actor processes on this host.
    Train(TrainArgs),
    /// Evaluate the checkpoint of a run directory with the greedy policy.
    Eval(EvalArgs),
    /// List the environments and their spaces.
    Envs,
    /// Benchmarks: `apex bench update` times one OFENet + SAC update.
    Bench(crate::bench::BenchArgs),
    /// Learning curves of runs (and of peers' JSON lines) as an SVG: return against
    /// wall-clock time and against env steps.
    Plot(crate::plot::PlotArgs),
    /// Certificates for actors on other hosts: `init` makes a CA, `issue NAME` a host's
    /// certificate and key signed by it (keys are written 0600; nothing is overwritten).
    #[command(subcommand)]
    Certs(CertsCommand),
}

#[derive(Subcommand)]
pub enum CertsCommand {
    /// Make the CA: DIR/ca.pem (copy it to every host) and DIR/ca.key (keep it here).
    Init {
        #[arg(long, default_value = "apex-certs")]
        dir: PathBuf,
    },
    /// Issue DIR/NAME.pem and DIR/NAME.key: with --router for the replay's host (list with
    /// --host every address actors connect to), without for an actor host, whose name is its
    /// identity in the run.
    Issue {
        name: String,
        /// The certificate of the run's router (the replay's host): it serves TLS.
        #[arg(long)]
        router: bool,
        /// A DNS name or IP address the router is reached at (repeatable).
        #[arg(long = "host", requires = "router")]
        hosts: Vec<String>,
        /// How long the certificate is valid: 365d, 12h, 30m, 90s.
        #[arg(long, default_value_t = apex_transport::certs::Validity::YEAR)]
        valid_for: apex_transport::certs::Validity,
        #[arg(long, default_value = "apex-certs")]
        dir: PathBuf,
    },
    /// On an actor host: a new key DIR/NAME.key (it never leaves this host) and the request
    /// DIR/NAME.csr, for `apex certs sign` where the CA key is.
    Request {
        name: String,
        #[arg(long, default_value = "apex-certs")]
        dir: PathBuf,
    },
    /// Where the CA key is: sign a request (`apex certs request`) as an actor host's
    /// certificate DIR/NAME.pem, to copy back to that host.
    Sign {
        csr: PathBuf,
        /// Replace the certificate already signed for that name (renewal; the key stays).
        #[arg(long)]
        renew: bool,
        /// How long the certificate is valid: 365d, 12h, 30m, 90s.
        #[arg(long, default_value_t = apex_transport::certs::Validity::YEAR)]
        valid_for: apex_transport::certs::Validity,
        #[arg(long, default_value = "apex-certs")]
        dir: PathBuf,
    },
}

/// A config enum from its TOML spelling (`sac`, `densenet`, …): one spelling for files and flags.
fn parse_enum<T: DeserializeOwned>(s: &str) -> Result<T, String> {
    T::deserialize(IntoDeserializer::<DeError>::into_deserializer(s)).map_err(|e| e.to_string())
}

#[derive(Args)]
pub struct TrainArgs {
    /// gymnasium id; picks the embedded preset for that env unless --config is given.
    #[arg(long)]
    pub env: Option<String>,
    /// sac | td3
    #[arg(long, value_parser = parse_enum::<Algo>)]
    pub algo: Option<Algo>,
    /// Feed the agent raw observations instead of OFENet features.
    #[arg(long)]
    pub no_ofe: bool,
    /// Actor and critic connectivity: densenet | mlp | resnet | d2rl
    #[arg(long, value_parser = parse_enum::<Arch>)]
    pub arch: Option<Arch>,
    /// Actor and critic units per layer.
    #[arg(long)]
    pub units: Option<usize>,
    /// Actor and critic hidden layers.
    #[arg(long)]
    pub layers: Option<usize>,
    /// Total env steps.
    #[arg(long)]
    pub steps: Option<usize>,
    /// Wall-clock budget of the run, e.g. 20m or 1h30m (time_limit); when spent, the run ends
    /// as on Ctrl-C: a final evaluation, a checkpoint and the summary.
    #[arg(long, value_parser = humantime::parse_duration)]
    pub time: Option<std::time::Duration>,
    #[arg(long)]
    pub seed: Option<u64>,
    /// cpu | gpu (gpu needs a `--features gpu` build)
    #[arg(long, value_parser = parse_enum::<DeviceChoice>)]
    pub device: Option<DeviceChoice>,
    /// TOML run config, layered on the env's preset (run/src/config.rs).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Where config, metrics and checkpoint go (default: runs/<env>-<algo>-s<seed>-<time>).
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// Continue the run in this directory from its checkpoint (--steps and --time may extend
    /// it), in the mode it ran in, with its own config: any other flag is refused.
    #[arg(long, conflicts_with_all = [
        "env", "algo", "no_ofe", "arch", "units", "layers", "seed", "config", "run_dir", "device",
        "actors", "envs_per_actor", "listen", "run_id", "ca", "cert", "key", "insecure", "no_apex",
    ])]
    pub resume: Option<PathBuf>,
    /// Actor processes of the distributed mode (default: the config's actors.count).
    #[arg(long, conflicts_with = "no_apex")]
    pub actors: Option<usize>,
    /// Environments per actor process (default: the config's actors.envs_per_actor).
    #[arg(long, conflicts_with = "no_apex")]
    pub envs_per_actor: Option<usize>,
    /// zenoh endpoint for actors on other hosts, e.g. tcp/0.0.0.0:7447 (repeatable; the
    /// config's transport.listen). Remote actors join with `apex-actor --connect`.
    #[arg(long, conflicts_with = "no_apex")]
    pub listen: Vec<String>,
    /// The run's id, for actors started before it (transport.run_id; default: new each start).
    #[arg(long, conflicts_with = "no_apex")]
    pub run_id: Option<String>,
    /// Mutual TLS for tls/ endpoints (transport.tls): the CA certificate, and this host's
    /// certificate and key (`apex certs`).
    #[arg(long, requires_all = ["cert", "key"], conflicts_with = "no_apex")]
    pub ca: Option<PathBuf>,
    #[arg(long, requires = "ca")]
    pub cert: Option<PathBuf>,
    #[arg(long, requires = "ca")]
    pub key: Option<PathBuf>,
    /// Allow a plaintext endpoint beyond loopback (transport.insecure).
    #[arg(long, conflicts_with = "no_apex")]
    pub insecure: bool,
    /// Train in this one process (the thesis' "w/o Ape-X" mode) instead of distributed.
    #[arg(long)]
    pub no_apex: bool,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
}

#[derive(Args)]
pub struct EvalArgs {
    #[arg(long)]
    pub run_dir: PathBuf,
    /// Episodes (default: the run's eval_episodes).
    #[arg(long)]
    pub episodes: Option<usize>,
    /// First episode seed (default: the run's evaluation seed).
    #[arg(long)]
    pub seed: Option<u64>,
}

pub fn resolve(args: &TrainArgs) -> Result<TrainConfig> {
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

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// `train`'s flags that take a value.
    const FLAGS: &[&str] = &[
        "algo",
        "arch",
        "units",
        "layers",
        "steps",
        "time",
        "seed",
        "device",
        "actors",
        "envs-per-actor",
        "listen",
        "run-id",
    ];

    fn value() -> impl Strategy<Value = String> {
        prop_oneof![
            "-?[0-9]{1,22}",
            "[0-9]{1,4}(ns|ms|s|m|h|d|y)?",
            "[a-z0-9./:_-]{0,16}",
            "(tcp|tls|quic|udp)/[a-z0-9.]{0,9}:[0-9]{0,6}",
            Just("nan".to_string()),
            Just("sac".to_string()),
            "\\PC{0,8}",
        ]
    }

    /// `--resume` takes `--steps`, `--time` and `--quiet`; every other flag of `train` is
    /// refused by name (it would otherwise be dropped without a word).
    #[test]
    fn resume_refuses_every_flag_it_would_not_apply() {
        use clap::CommandFactory;
        let cli = Cli::command();
        let train = cli.find_subcommand("train").unwrap();
        let kept = ["resume", "steps", "time", "quiet", "help"];
        let mut checked = 0;
        for arg in train.get_arguments() {
            let Some(long) = arg.get_long() else { continue };
            if kept.contains(&long) {
                continue;
            }
            let value = match long {
                "algo" => "sac",
                "arch" => "mlp",
                "device" => "cpu",
                "listen" => "tcp/127.0.0.1:7447",
                "run-id" => "r1",
                _ => "1",
            };
            let mut argv = vec!["apex", "train", "--resume", "runs/x"];
            let flag = format!("--{long}");
            match long {
                // These come as one: the others named with it.
                "ca" | "cert" | "key" => argv.extend(["--ca", "a", "--cert", "b", "--key", "c"]),
                _ if arg.get_action().takes_values() => argv.extend([flag.as_str(), value]),
                _ => argv.push(&flag),
            }
            let err = match Cli::try_parse_from(&argv) {
                Err(e) => e.to_string(),
                Ok(_) => panic!("{argv:?} was taken"),
            };
            assert!(
                err.contains("--resume") && err.contains("cannot be used"),
                "{argv:?}: {err}"
            );
            checked += 1;
        }
        assert!(checked >= 19, "{checked} flags");
        for ok in [vec!["--steps", "10"], vec!["--time", "1m"], vec!["--quiet"]] {
            let argv = [vec!["apex", "train", "--resume", "runs/x"], ok].concat();
            assert!(Cli::try_parse_from(&argv).is_ok(), "{argv:?}");
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(400))]

        /// Any value of any flag, alone or with another: a config that validates, or an error
        /// that names the flag (as clap spells it or as its config key does); never a panic.
        #[test]
        fn any_flag_value_is_a_valid_config_or_an_error_naming_the_flag(
            flags in proptest::collection::vec((proptest::sample::select(FLAGS), value()), 1..3),
        ) {
            let mut argv = vec!["apex".to_string(), "train".into()];
            for (flag, v) in &flags {
                argv.push(format!("--{flag}={v}"));
            }
            let named = |e: &str| {
                flags.iter().any(|(f, _)| e.contains(f) || e.contains(&f.replace('-', "_")))
            };
            match Cli::try_parse_from(&argv) {
                Err(e) => {
                    let e = e.to_string();
                    prop_assert!(named(&e), "{argv:?}: {e}");
                }
                Ok(Cli { command: Command::Train(args) }) => match resolve(&args) {
                    Ok(cfg) => prop_assert!(cfg.validate().is_ok()),
                    Err(e) => {
                        let e = format!("{e:#}");
                        prop_assert!(named(&e), "{argv:?}: {e}");
                    }
                },
                Ok(_) => prop_assert!(false, "{argv:?} parsed as another command"),
            }
        }
    }
}
