//! `apex bench`: the timings the issues quote, printed as `RESULT apex <what> <size> <value>`
//! lines in the same shape as the peers' scripts, so a driver (`scripts/bench-*`) can
//! interleave apex with the peer and compare medians.

mod env_bridge;
mod envs;
mod nets;
mod replay;
mod segments;
mod transport;

use anyhow::Result;
use clap::{Args, ValueEnum};

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum What {
    /// One OFENet + SAC update at batch 256.
    Update,
    /// Batch-32 action sampling through phi_s and the actor.
    Infer,
    /// The effective rank of the critic's features on one batch of 256, as each evaluation
    /// computes it on the learner's thread.
    Srank,
    /// Prioritized replay at capacity 1M: add, sample(256), update, sample+update cycles.
    Replay,
    /// Actor processes → apex-replay over shared memory, batches of --rows transitions.
    Ingest,
    /// A full 1M-transition replay written to its MCAP segments, then rebuilt from them.
    Recover,
    /// One --bytes weight snapshot to --actors subscriber processes.
    Broadcast,
    /// Steps per second of one --env on one core: random actions, auto-reset.
    Envs,
    /// The envs of a server of `--env ext:NAME` on this host, driven as an actor drives them:
    /// steps per second and the cycle observation → action → observation.
    EnvBridge,
}

/// zenoh's link for `--remote`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum NetLink {
    Tcp,
    /// Mutual TLS over TCP.
    Tls,
    /// Mutual TLS over QUIC (UDP), the same certificates.
    Quic,
}

impl NetLink {
    fn name(self) -> &'static str {
        match self {
            Self::Tcp => "tcp",
            Self::Tls => "tls",
            Self::Quic => "quic",
        }
    }
}

#[derive(Args, Debug)]
pub struct BenchArgs {
    what: What,
    /// Actor and critic width U.
    #[arg(long, default_value_t = 256)]
    units: usize,
    /// Update, infer, srank: BatchNorm in OFENet's layers, as the MuJoCo preset (the peer's `bn`).
    #[arg(long)]
    bn: bool,
    /// Update, infer, srank: actor and critics as MLP-DenseNets, as the presets (the peer's `dense`).
    #[arg(long)]
    dense: bool,
    /// Update: no OFENet, the critics and actor on the raw observation (the thesis'
    /// *Original*, `apex train --no-ofe`); the peer has no such row.
    #[arg(long)]
    no_ofe: bool,
    /// Update: the learner's threads (`learner.threads`; 0 = every core), as the peer's
    /// `threads` argument, whose default is 2.
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Timed repetitions; each prints one RESULT line.
    #[arg(long, default_value_t = 5)]
    reps: usize,
    /// Calls per repetition.
    #[arg(long, default_value_t = 20)]
    steps: usize,
    /// Untimed calls first.
    #[arg(long, default_value_t = 5)]
    warmup: usize,
    /// Actor processes (ingest: senders; broadcast: receivers).
    #[arg(long, default_value_t = 2)]
    actors: usize,
    /// Transitions per batch (ingest).
    #[arg(long, default_value_t = 1024)]
    rows: usize,
    /// Batches each actor sends (ingest).
    #[arg(long, default_value_t = 2000)]
    batches: usize,
    /// Ingest: the replay keeps no segments on disk (`[persistence] enabled = false`).
    #[arg(long)]
    no_persist: bool,
    /// Ingest: the producers send transitions of `--env` under uniform random actions (64
    /// batches collected before the clock starts, then sent in turn) instead of the peers'
    /// synthetic rows, so that the segments compress what a run writes.
    #[arg(long)]
    rollouts: bool,
    /// Ingest, recover: how the segments' chunks are compressed (`[persistence] compression`).
    #[arg(long, value_parser = ["zstd", "lz4", "none"], default_value = "zstd")]
    compression: String,
    /// Snapshot size (broadcast).
    #[arg(long, default_value_t = 20_000_000)]
    bytes: usize,
    /// The env to step (envs; ingest with --rollouts; env-bridge: `ext:NAME`).
    #[arg(long, default_value = "HalfCheetah-v5")]
    env: String,
    /// Env-bridge: the policy is that of this env's preset (e.g. HalfCheetah-v5, whose networks
    /// take longer to act) instead of the served env's.
    #[arg(long)]
    preset: Option<String>,
    /// Ingest, broadcast: the actors are remote, over zenoh (plain TCP unless named), not
    /// shared memory.
    #[arg(long, value_enum, num_args = 0..=1, default_missing_value = "tcp")]
    remote: Option<NetLink>,
    /// With --remote: the address the other side connects to (the replay listens on all
    /// addresses then); default loopback.
    #[arg(long, requires = "remote")]
    host: Option<String>,
    /// Broadcast with --remote: run the subscribers in this network namespace (`ip netns`).
    #[arg(long, requires = "remote")]
    netns: Option<String>,
    /// Broadcast with --remote: the subscribers share one download through their host's
    /// relay (`apex-actor --relay`), started beside them.
    #[arg(long)]
    relay: bool,
    /// Internal: the other side of a transport bench.
    #[arg(long, hide = true)]
    role: Option<String>,
    #[arg(long, hide = true)]
    run_id: Option<String>,
    #[arg(long, hide = true)]
    connect: Option<String>,
    #[arg(long, hide = true)]
    certs: Option<std::path::PathBuf>,
}

pub fn run(args: BenchArgs) -> Result<()> {
    match args.what {
        What::Update => nets::update(&args),
        What::Infer => nets::infer(&args),
        What::Srank => nets::srank(&args),
        What::Replay => replay::run(&args),
        What::Ingest => transport::ingest(&args),
        What::Recover => segments::recover(&args),
        What::Broadcast => transport::broadcast(&args),
        What::Envs => envs::run(&args),
        What::EnvBridge => env_bridge::run(&args),
    }
}
