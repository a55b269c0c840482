//! Reverb's `SampleToInsertRatio` rate limiter: sampling waits until the replay holds
//! `min_size` transitions, and afterwards the number of sampled transitions is kept within
//! `tolerance` of `samples_per_insert × inserted`, blocking whichever side runs ahead. It bounds
//! the replay ratio whatever the relative speed of actors and learner.

use crate::ReplayError;
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RateLimiterConfig {
    /// No sampling before this many transitions were inserted.
    pub min_size: u64,
    /// Target sampled transitions per inserted transition (0 = no ratio, only `min_size`).
    pub samples_per_insert: f64,
    /// Allowed drift from the target, in sampled transitions.
    pub tolerance: f64,
}

impl Default for RateLimiterConfig {
    fn default() -> Self {
        Self {
            min_size: 10_000,
            samples_per_insert: 0.0,
            tolerance: 0.0,
        }
    }
}

#[derive(Clone, Debug)]
pub struct RateLimiter {
    cfg: RateLimiterConfig,
    inserted: u64,
    sampled: u64,
    // Reverb's bounds on `inserted · spi − sampled`.
    min_diff: f64,
    max_diff: f64,
}

impl RateLimiter {
    pub fn new(cfg: RateLimiterConfig) -> Result<Self, ReplayError> {
        let bad = |key, reason: &str| ReplayError::BadConfig {
            key,
            reason: reason.to_string(),
        };
        if !(cfg.samples_per_insert >= 0.0 && cfg.samples_per_insert.is_finite()) {
            return Err(bad("samples_per_insert", "must be a non-negative number"));
        }
        if !(cfg.tolerance >= 0.0 && cfg.tolerance.is_finite()) {
            return Err(bad("tolerance", "must be a non-negative number"));
        }
        if cfg.samples_per_insert > 0.0 && cfg.tolerance < cfg.samples_per_insert.max(1.0) {
            return Err(bad(
                "tolerance",
                "must be at least max(1, samples_per_insert), or neither side could ever move",
            ));
        }
        let centre = cfg.samples_per_insert * cfg.min_size as f64;
        Ok(Self {
            min_diff: centre - cfg.tolerance,
            max_diff: centre + cfg.tolerance,
            cfg,
            inserted: 0,
            sampled: 0,
        })
    }

    fn ratio_on(&self) -> bool {
        self.cfg.samples_per_insert > 0.0
    }

    /// Whether `n` more transitions may be sampled now.
    pub fn can_sample(&self, n: u64) -> bool {
        if self.inserted < self.cfg.min_size {
            return false;
        }
        !self.ratio_on()
            || self.inserted as f64 * self.cfg.samples_per_insert - (self.sampled + n) as f64
                >= self.min_diff
    }

    /// Whether `n` more transitions may be inserted now. Inserts while the replay is below
    /// `min_size` are never held back, so it can always fill (sampling could not unblock them).
    /// With batched inserts the tolerance must cover `n × samples_per_insert`.
    pub fn can_insert(&self, n: u64) -> bool {
        if !self.ratio_on() || self.inserted < self.cfg.min_size {
            return true;
        }
        (self.inserted + n) as f64 * self.cfg.samples_per_insert - self.sampled as f64
            <= self.max_diff
    }

    /// Counts `inserted` transitions as done and sampled exactly on target, as for a replay
    /// restored from a snapshot.
    pub fn resume_at(&mut self, inserted: u64) {
        self.inserted = inserted;
        let past_min = inserted.saturating_sub(self.cfg.min_size) as f64;
        self.sampled = (past_min * self.cfg.samples_per_insert) as u64;
    }

    pub fn inserted(&mut self, n: u64) {
        self.inserted += n;
    }

    pub fn sampled(&mut self, n: u64) {
        self.sampled += n;
    }

    /// Sampled transitions per inserted transition so far (after `min_size`).
    pub fn samples_per_insert(&self) -> f64 {
        self.sampled as f64 / (self.inserted.saturating_sub(self.cfg.min_size).max(1)) as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sampling_waits_for_the_minimum_size() {
        let mut r = RateLimiter::new(RateLimiterConfig {
            min_size: 100,
            ..Default::default()
        })
        .unwrap();
        r.inserted(99);
        assert!(!r.can_sample(1));
        r.inserted(1);
        assert!(r.can_sample(1_000_000), "no ratio: only the minimum size");
    }

    #[test]
    fn holds_the_ratio_within_the_tolerance_whoever_runs_ahead() {
        // A greedy learner (sample whenever allowed) against an actor that inserts in bursts.
        let cfg = RateLimiterConfig {
            min_size: 1000,
            samples_per_insert: 8.0,
            tolerance: 512.0,
        };
        let mut r = RateLimiter::new(cfg.clone()).unwrap();
        let (mut ins, mut smp) = (0u64, 0u64);
        for round in 0..10_000 {
            let burst = 1 + (round % 7) as u64 * 10;
            if r.can_insert(burst) {
                r.inserted(burst);
                ins += burst;
            }
            for _ in 0..50 {
                if r.can_sample(256) {
                    r.sampled(256);
                    smp += 256;
                }
            }
            if ins >= cfg.min_size {
                let drift = (ins - cfg.min_size) as f64 * cfg.samples_per_insert - smp as f64;
                assert!(
                    drift.abs() <= cfg.tolerance + 256.0 + 8.0 * 70.0,
                    "drift {drift}"
                );
            }
        }
        let got = r.samples_per_insert();
        assert!((got - 8.0).abs() < 0.1, "samples per insert {got}");
        assert!(smp > 0 && ins > cfg.min_size);
    }

    #[test]
    fn a_tolerance_that_locks_both_sides_is_refused() {
        let err = RateLimiter::new(RateLimiterConfig {
            min_size: 10,
            samples_per_insert: 4.0,
            tolerance: 1.0,
        })
        .unwrap_err();
        assert!(err.to_string().contains("tolerance"), "{err}");
    }
}
