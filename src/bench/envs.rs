//! Env steps per second on one core: random uniform actions, auto-reset on termination or
//! truncation, the env as `make` builds it (time limit included). The same protocol as
//! `envs/mujoco/gymnasium_steps.py`, which `scripts/bench-envs` interleaves with it.

use super::BenchArgs;
use anyhow::Result;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use std::time::Instant;

pub fn run(args: &BenchArgs) -> Result<()> {
    let mut env = apex_envs::make(&args.env)?;
    let spec = env.spec().clone();
    let mut obs = vec![0.0f32; spec.obs_dim()];
    let mut action = vec![0.0f32; spec.act_dim()];
    let mut rng = StdRng::seed_from_u64(0);
    env.reset(Some(0), &mut obs)?;
    let mut run = |steps: usize| -> Result<()> {
        for _ in 0..steps {
            for (a, (lo, hi)) in action
                .iter_mut()
                .zip(spec.action_space.low.iter().zip(&spec.action_space.high))
            {
                *a = rng.random_range(*lo..*hi);
            }
            let out = env.step(&action, &mut obs)?;
            if out.terminated || out.truncated {
                env.reset(None, &mut obs)?;
            }
        }
        Ok(())
    };
    run(args.warmup)?;
    for _ in 0..args.reps {
        let t = Instant::now();
        run(args.steps)?;
        let per_s = args.steps as f64 / t.elapsed().as_secs_f64();
        println!("RESULT apex env {} {per_s:.0}", args.env);
    }
    Ok(())
}
