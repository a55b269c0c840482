//! The envs of a server on this host (`apexrl.serve`, started beforehand: `scripts/bench-env-
//! bridge` does), driven as an actor drives them: by its [`Collector`], with the `ext` preset's
//! policy (or `--preset`'s) acting on the envs' observations (batched, with exploration noise), in two halves
//! where the server steps a part of its envs. Prints the env steps per second of all the envs
//! (`RESULT apex env-bridge <env> <steps/s>`), and per repetition the p50 and p99 of one cycle,
//! observation → action → the next observation of every env (`env-bridge-cycle-p50` / `-p99`,
//! µs), which holds the inference, the round trip and the server's own stepping; and the p50 of
//! one inference of the envs stepped at once (`env-bridge-infer-p50`, µs).

use super::BenchArgs;
use anyhow::{Context, Result};
use apex_actor::Collector;
use apex_actor::ext_env::{ExtEnv, served_name};
use apex_envs::BatchEnv;
use apex_learner::Agent;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

pub fn run(args: &BenchArgs) -> Result<()> {
    let name = served_name(&args.env).context("--env ext:NAME: the served env to drive")?;
    let stop = Arc::new(AtomicBool::new(false));
    let mut envs = ExtEnv::connect(name, 0, stop, &apex_telemetry::Metrics::new())?;
    let train = apex_run::TrainConfig::preset(args.preset.as_deref().unwrap_or(&args.env))?;
    let spec = envs.spec().clone();
    let (d, a, n) = (spec.obs_dim(), spec.act_dim(), envs.len());
    let agent = Agent::new(
        &train.learner,
        d,
        a,
        apex_nets::device(train.learner.device)?,
    );
    let policy = agent.policy();
    // The envs one step holds: a half where the server steps a part of them.
    let at_once = envs.halves().map_or(n, |h| h.half(0).len());
    // Sorted first.
    let quantile = |v: &[f64], q: f64| v[((v.len() - 1) as f64 * q) as usize];
    let infer = {
        let (obs, eps) = (&envs.obs()[..at_once * d], vec![0.0; at_once * a]);
        let mut t: Vec<f64> = (0..200)
            .map(|_| {
                let t = Instant::now();
                std::hint::black_box(policy.act(obs, Some(&eps)));
                t.elapsed().as_secs_f64() * 1e6
            })
            .collect();
        t.sort_by(f64::total_cmp);
        quantile(&t, 0.5)
    };
    let mut collector = Collector::new(Box::new(envs), train.exploration(), 0);
    // One cycle: until every env has stepped once.
    let mut cycle = || -> Result<()> {
        let mut stepped = 0;
        while stepped < n {
            stepped += collector.step(Some(&policy))?.transitions.len();
        }
        Ok(())
    };
    for _ in 0..args.warmup {
        cycle()?;
    }
    for _ in 0..args.reps {
        let mut cycles = Vec::new();
        let t = Instant::now();
        for _ in 0..args.steps {
            let c = Instant::now();
            cycle()?;
            cycles.push(c.elapsed().as_secs_f64() * 1e6);
        }
        let per_s = (args.steps * n) as f64 / t.elapsed().as_secs_f64();
        let env = &args.env;
        println!("RESULT apex env-bridge {env} {per_s:.0}");
        cycles.sort_by(f64::total_cmp);
        for (what, q) in [("cycle-p50", 0.5), ("cycle-p99", 0.99)] {
            println!(
                "RESULT apex env-bridge-{what} {env} {:.1}",
                quantile(&cycles, q)
            );
        }
        println!("RESULT apex env-bridge-infer-p50 {env} {infer:.1}");
    }
    Ok(())
}
