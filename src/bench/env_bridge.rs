//! The envs of a server on this host (`apexrl.serve`, started beforehand: `scripts/bench-env-
//! bridge` does), driven as an actor drives them: at every step the `ext` preset's policy acts
//! on all the envs' observations (one batched forward, with exploration noise), then one round
//! trip to the server steps them all. Prints the env steps per second of all the envs
//! (`RESULT apex env-bridge <env> <steps/s>`), and per repetition the p50 and p99 of one cycle,
//! observation → action → the next observation (`env-bridge-cycle-p50` / `-p99`, µs), which
//! holds the inference, the round trip and the server's own stepping.

use super::BenchArgs;
use anyhow::{Context, Result};
use apex_actor::ext_env::{ExtEnv, served_name};
use apex_envs::BatchEnv;
use apex_learner::Agent;
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, StandardNormal};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

pub fn run(args: &BenchArgs) -> Result<()> {
    let name = served_name(&args.env).context("--env ext:NAME: the served env to drive")?;
    let stop = Arc::new(AtomicBool::new(false));
    let mut envs = ExtEnv::connect(name, 0, stop, &apex_telemetry::Metrics::new())?;
    let cfg = apex_run::TrainConfig::preset(&args.env)?.learner;
    let spec = envs.spec().clone();
    let (d, a, n) = (spec.obs_dim(), spec.act_dim(), envs.len());
    let agent = Agent::new(&cfg, d, a, apex_nets::device(cfg.device)?);
    let policy = agent.policy();
    let mut rng = StdRng::seed_from_u64(0);
    let mut actions = vec![0.0f32; n * a];
    // One cycle; returns the inference's µs.
    let mut step = |rng: &mut StdRng| -> Result<f64> {
        let t = Instant::now();
        let eps: Vec<f32> = (0..n * a).map(|_| StandardNormal.sample(rng)).collect();
        let unit = policy.act(envs.obs(), Some(&eps));
        for (u, x) in unit.chunks_exact(a).zip(actions.chunks_exact_mut(a)) {
            spec.action_space.from_unit(u, x);
        }
        let infer = t.elapsed().as_secs_f64() * 1e6;
        envs.step(&actions)?;
        Ok(infer)
    };
    for _ in 0..args.warmup {
        step(&mut rng)?;
    }
    let quantile = |v: &[f64], q: f64| v[((v.len() - 1) as f64 * q) as usize];
    for _ in 0..args.reps {
        let (mut cycles, mut infers) = (Vec::new(), Vec::new());
        let t = Instant::now();
        for _ in 0..args.steps {
            let c = Instant::now();
            infers.push(step(&mut rng)?);
            cycles.push(c.elapsed().as_secs_f64() * 1e6);
        }
        let per_s = (args.steps * n) as f64 / t.elapsed().as_secs_f64();
        let env = &args.env;
        println!("RESULT apex env-bridge {env} {per_s:.0}");
        cycles.sort_by(f64::total_cmp);
        infers.sort_by(f64::total_cmp);
        for (what, v, q) in [
            ("cycle-p50", &cycles, 0.5),
            ("cycle-p99", &cycles, 0.99),
            ("infer-p50", &infers, 0.5),
        ] {
            println!("RESULT apex env-bridge-{what} {env} {:.1}", quantile(v, q));
        }
    }
    Ok(())
}
