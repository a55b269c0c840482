//! Network timings against `torch_ofe_sac_update.py`: one OFENet + SAC update, and batch-32
//! inference (`scripts/bench-update` interleaves the two).

use super::BenchArgs;
use anyhow::Result;
use apex_learner::{Agent, LearnerConfig};
use apex_nets::{Activation, Arch, OfenetConfig, TorsoConfig};
use apex_proto::Batch;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use std::fmt::Display;
use std::time::Instant;

// The peer's problem size (`torch_ofe_sac_update.py`): HalfCheetah-like dims, batch 256.
const OBS: usize = 17;
const ACT: usize = 6;
const BATCH: usize = 256;
const INFER_BATCH: usize = 32;

/// The peer's exact networks: OFENet 8×30 Swish DenseNet (BatchNorm in every layer with
/// `--bn`; none with `--no-ofe`), SAC actor and critics as 2×U ReLU MLPs (MLP-DenseNets with
/// `--dense`), Adam 3e-4 everywhere.
fn peer_config(args: &BenchArgs) -> LearnerConfig {
    let torso = TorsoConfig {
        arch: if args.dense {
            Arch::Densenet
        } else {
            Arch::Mlp
        },
        units: args.units,
        layers: 2,
        activation: Activation::Relu,
        batch_norm: false,
    };
    LearnerConfig {
        batch_size: BATCH,
        threads: args.threads,
        use_ofenet: !args.no_ofe,
        ofenet: OfenetConfig {
            layers: 8,
            total_units: 240,
            activation: Activation::Swish,
            batch_norm: args.bn,
            target_dims: Vec::new(),
            target_tau: None,
        },
        actor: torso.clone(),
        critic: torso,
        ..LearnerConfig::default()
    }
}

fn normal(rng: &mut StdRng, n: usize) -> Vec<f32> {
    (0..n).map(|_| StandardNormal.sample(rng)).collect()
}

fn agent(args: &BenchArgs) -> Result<Agent> {
    let cfg = peer_config(args);
    Ok(Agent::new(&cfg, OBS, ACT, apex_nets::device(cfg.device)?))
}

/// `apex`, `apex-bn`, `apex-dense` or `apex-bn-dense`, as the peer names the same networks;
/// `apex-1t-…` with `--threads 1`, as the peer names a thread count other than its default 2.
fn name(args: &BenchArgs) -> String {
    let mut name = "apex".to_string();
    if ![0, 2].contains(&args.threads) {
        name.push_str(&format!("-{}t", args.threads));
    }
    for (on, flag) in [
        (args.bn, "-bn"),
        (args.dense, "-dense"),
        (args.no_ofe, "-no-ofe"),
    ] {
        if on {
            name.push_str(flag);
        }
    }
    name
}

/// A batch of the peer's shape: normal observations and rewards, uniform actions.
fn batch() -> Batch {
    let mut rng = StdRng::seed_from_u64(0);
    Batch {
        n: BATCH,
        obs: normal(&mut rng, BATCH * OBS),
        action: (0..BATCH * ACT)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect(),
        reward: normal(&mut rng, BATCH),
        next_obs: normal(&mut rng, BATCH * OBS),
        done: vec![0.0; BATCH],
    }
}

/// One `RESULT` line per run of updates, then one `GEMM` line: the GFLOP (two per
/// multiply-add) of one update's dense GEMMs, which `scripts/bench-update` turns into GFLOP/s
/// beside the cores' FMA peak.
pub fn update(args: &BenchArgs) -> Result<()> {
    let mut agent = agent(args)?;
    let batch = batch();
    let before = apex_nets::multiply_adds();
    time_ms(args, "update", "loss", || agent.update(&batch).critic_loss);
    let calls = (args.warmup + args.reps * args.steps).max(1) as f64;
    let gflop = 2.0 * (apex_nets::multiply_adds() - before) as f64 / calls * 1e-9;
    println!("GEMM {} update {} {gflop:.4}", name(args), args.units);
    Ok(())
}

/// What an evaluation adds to the learner's thread: `srank` of `Q1`'s penultimate features on
/// one batch (the preset critic's are 256 × 1015 with `--bn --dense`).
pub fn srank(args: &BenchArgs) -> Result<()> {
    let agent = agent(args)?;
    let batch = batch();
    time_ms(args, "srank", "srank", || agent.srank(&batch));
    Ok(())
}

/// `--warmup` untimed calls, then one `RESULT` line of milliseconds per call for each of
/// `--reps` runs of `--steps` calls, ending with `label=` the last call's value (formatted once,
/// after the clock stops).
fn time_ms<T: Display>(args: &BenchArgs, what: &str, label: &str, mut call: impl FnMut() -> T) {
    for _ in 0..args.warmup {
        call();
    }
    for _ in 0..args.reps {
        let t = Instant::now();
        let mut last = None;
        for _ in 0..args.steps {
            last = Some(call());
        }
        let ms = t.elapsed().as_secs_f64() * 1e3 / args.steps as f64;
        let said = last.map_or(String::new(), |v| format!(" {label}={v:.4}"));
        println!("RESULT {} {what} {} {ms:.4}{said}", name(args), args.units);
    }
}

pub fn infer(args: &BenchArgs) -> Result<()> {
    let agent = agent(args)?;
    let mut rng = StdRng::seed_from_u64(0);
    let policy = agent.policy();
    let obs = normal(&mut rng, INFER_BATCH * OBS);
    let act = |rng: &mut StdRng| {
        let eps = normal(rng, INFER_BATCH * ACT);
        policy.act(&obs, Some(&eps))
    };
    for _ in 0..args.warmup * 10 {
        act(&mut rng);
    }
    for _ in 0..args.reps {
        let t = Instant::now();
        for _ in 0..args.steps {
            std::hint::black_box(act(&mut rng));
        }
        let us = t.elapsed().as_secs_f64() * 1e6 / args.steps as f64;
        println!("RESULT {} infer {} {us:.3}", name(args), args.units);
    }
    Ok(())
}
