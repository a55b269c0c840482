//! Prioritized replay timings, the same protocol as `transport_replay_peers.py cpprb`:
//! capacity 1M, α 0.6, β 0.4; add 2M transitions in batches of 1024; give all 1M slots random
//! priorities; then 2,000 × sample(256), 2,000 × priority updates of 256 sampled keys, and
//! 2,000 sample+update cycles. `scripts/bench-replay` interleaves it with cpprb.

use super::BenchArgs;
use anyhow::Result;
use apex_replay::{PrioritizedBatch, PrioritizedConfig, PrioritizedReplay, Transitions};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use std::time::Instant;

const OBS: usize = 17;
const ACT: usize = 6;
const CAPACITY: usize = 1_000_000;
const ADD_BATCH: usize = 1024;
const SAMPLE: usize = 256;
const ITERS: usize = 2000;

pub fn run(args: &BenchArgs) -> Result<()> {
    // The peer's batch: row i holds i in obs, 0.5 in action, i+1 in next obs.
    let i: Vec<f32> = (0..ADD_BATCH).map(|i| i as f32).collect();
    let obs: Vec<f32> = i.iter().flat_map(|&x| [x; OBS]).collect();
    let next_obs: Vec<f32> = i.iter().flat_map(|&x| [x + 1.0; OBS]).collect();
    let action = vec![0.5f32; ADD_BATCH * ACT];
    let terminated: Vec<u8> = (0..ADD_BATCH).map(|k| (k % 1000 == 0) as u8).collect();
    let rows = Transitions {
        obs: &obs,
        action: &action,
        reward: &i,
        next_obs: &next_obs,
        terminated: &terminated,
        truncated: &vec![0; ADD_BATCH],
    };
    let mut rng = StdRng::seed_from_u64(0);
    for _ in 0..args.reps {
        let cfg = PrioritizedConfig {
            capacity: CAPACITY,
            beta_anneal_batches: 0,
            ..PrioritizedConfig::default()
        };
        let mut r = PrioritizedReplay::new(cfg, OBS, ACT)?;
        let t = Instant::now();
        let mut added = 0;
        while added < 2 * CAPACITY {
            r.insert_batch(&rows, None)?;
            added += ADD_BATCH;
        }
        let add = added as f64 / t.elapsed().as_secs_f64();
        let all: Vec<u64> = (r.inserted() - CAPACITY as u64..r.inserted()).collect();
        let pri: Vec<f32> = (0..CAPACITY).map(|_| rng.random::<f32>() * 2.0).collect();
        r.update_priorities(&all, &pri)?;

        let mut out = PrioritizedBatch::default();
        let t = Instant::now();
        for _ in 0..ITERS {
            r.sample(SAMPLE, &mut rng, &mut out)?;
        }
        let sample = ITERS as f64 / t.elapsed().as_secs_f64();

        let mut keys = Vec::new();
        for _ in 0..64 {
            r.sample(SAMPLE, &mut rng, &mut out)?;
            keys.push(out.keys.clone());
        }
        let td: Vec<f32> = (0..SAMPLE).map(|_| rng.random::<f32>()).collect();
        let t = Instant::now();
        for k in 0..ITERS {
            r.update_priorities(&keys[k % 64], &td)?;
        }
        let update = ITERS as f64 / t.elapsed().as_secs_f64();

        let t = Instant::now();
        for _ in 0..ITERS {
            r.sample(SAMPLE, &mut rng, &mut out)?;
            r.update_priorities(&out.keys, &td)?;
        }
        let cycle = ITERS as f64 / t.elapsed().as_secs_f64();
        println!("RESULT apex replay-add 1024 {:.3}", add / 1e6);
        println!("RESULT apex replay-sample 256 {sample:.0}");
        println!("RESULT apex replay-update 256 {update:.0}");
        println!("RESULT apex replay-cycle 256 {cycle:.0}");
    }
    Ok(())
}
