//! The replay's segments (`apex_replay::segments`) at full size: a 1M-transition replay of
//! HalfCheetah's shape (obs 17, act 6) written as a run writes it (batches of 64, the actors'
//! flush size, through the writer thread), then rebuilt from its files as a restarted replay
//! does. The values are a random walk with noise in every bit of the mantissa, like real
//! observations, so the compression is not flattered. Prints the recovery time, the write
//! rate and the bytes on disk per transition.

use super::BenchArgs;
use anyhow::{Result, ensure};
use apex_proto::TransitionBuf;
use apex_proto::wire::TransitionBatch;
use apex_replay::segments::{self, Persist, PersistConfig, SegmentMeta};
use apex_replay::{PrioritizedConfig, PrioritizedReplay};
use apex_telemetry::Metrics;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use std::time::Instant;

const OBS: usize = 17;
const ACT: usize = 6;
const CAPACITY: usize = 1_000_000;
const BATCH: usize = 64;

pub fn recover(args: &BenchArgs) -> Result<()> {
    let meta = SegmentMeta {
        obs_dim: OBS,
        act_dim: ACT,
        env: "HalfCheetah-v5".into(),
        spec_hash: 1,
    };
    let cfg = PrioritizedConfig {
        capacity: CAPACITY,
        ..PrioritizedConfig::default()
    };
    let mut rng = StdRng::seed_from_u64(0);
    let mut walk = vec![0f32; OBS];
    let batches: Vec<TransitionBuf> = (0..CAPACITY / BATCH)
        .map(|_| {
            let mut obs = Vec::with_capacity(BATCH * OBS);
            let mut next_obs = Vec::with_capacity(BATCH * OBS);
            for _ in 0..BATCH {
                obs.extend_from_slice(&walk);
                for x in &mut walk {
                    *x += rng.random_range(-0.05f32..0.05);
                }
                next_obs.extend_from_slice(&walk);
            }
            let action = (0..BATCH * ACT)
                .map(|_| rng.random_range(-1f32..1.0))
                .collect();
            let reward = (0..BATCH).map(|_| rng.random_range(-1f32..5.0)).collect();
            TransitionBuf::from_columns(
                obs,
                action,
                reward,
                next_obs,
                vec![0; BATCH],
                vec![0; BATCH],
            )
        })
        .collect();
    for _ in 0..args.reps {
        let dir = tempfile::tempdir()?;
        let path = dir.path().join(segments::DIR);
        let persist: PersistConfig =
            toml::from_str(&format!("compression = \"{}\"", args.compression))?;
        let mut p = Persist::start(&path, &persist, &cfg, meta.clone(), None, &Metrics::new())?;
        let mut replay = PrioritizedReplay::new(cfg.clone(), OBS, ACT)?;
        let t = Instant::now();
        for (seq, b) in batches.iter().enumerate() {
            let batch = TransitionBatch {
                actor: 0,
                stream: 1,
                seq: seq as u64,
                rows: b.rows(),
                priority: None,
            };
            let key = replay.insert_batch(&batch.rows, None)?;
            p.append(key, &batch);
        }
        let stats = p.close(replay.priority_state());
        let write = t.elapsed().as_secs_f64();
        ensure!(stats.not_persisted == 0, "the disk fell behind: {stats:?}");
        let disk: u64 = std::fs::read_dir(&path)?
            .flatten()
            .filter_map(|e| e.metadata().ok())
            .map(|m| m.len())
            .sum();
        let t = Instant::now();
        let back = segments::recover(&path, &cfg, &meta)?;
        let secs = t.elapsed().as_secs_f64();
        let restored = back.map_or(0, |r| r.report.rows_restored);
        ensure!(
            restored == CAPACITY as u64,
            "restored {restored} of {CAPACITY}"
        );
        println!(
            "RESULT apex recover {CAPACITY} {secs:.3} s; {} written at {:.2} M transitions/s, disk={:.1} B/transition ({:.1} B raw)",
            args.compression,
            CAPACITY as f64 / write / 1e6,
            disk as f64 / CAPACITY as f64,
            (4 * (2 * OBS + ACT + 1) + 2) as f64 + 32.0 / BATCH as f64,
        );
    }
    Ok(())
}
