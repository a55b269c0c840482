//! Reverb's `SampleToInsertRatio` rate limiter, with the Ape-X warm-up as its own phase.
//!
//! **Warm-up.** Sampling waits until the replay holds `min_size` transitions (the actors act
//! uniformly at random until the learner's first policy). Pre-training batches (OFENet's
//! auxiliary updates, [`Draw::Pretrain`]) may be drawn from then on and are not counted; with
//! `hold_warm_up`, inserts past `min_size` wait until the learner asks for its first update
//! batch — it has just published its first policy — so the replay holds `min_size` random
//! transitions (plus the batch that crossed it), not whatever the actors collect while OFENet
//! pre-trains (tried at 70 env steps per update: 700k random transitions).
//!
//! **Training.** From the first update batch on, the update batches sampled are kept within
//! `tolerance` of `samples_per_insert × (transitions inserted since)`, blocking whichever side
//! runs ahead. It bounds the replay ratio whatever the relative speed of actors and learner.
//! With `max_samples_per_insert` the ratio is a band instead: inserts still wait for the
//! learner to keep `samples_per_insert`, but the learner may sample up to
//! `max_samples_per_insert` per insert before it waits, so a slow env (a robot) gets more
//! updates from a learner that would otherwise sit idle.

use crate::ReplayError;
use apex_proto::Draw;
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
    /// The most sampled transitions per inserted one that the learner may run up to while the
    /// actors are slower (0 = `samples_per_insert`: a fixed ratio).
    pub max_samples_per_insert: f64,
    /// Past `min_size`, inserts wait for the learner's first update batch (see the module doc).
    /// Off for a replay that no learner samples.
    pub hold_warm_up: bool,
}

impl Default for RateLimiterConfig {
    fn default() -> Self {
        Self {
            min_size: 10_000,
            samples_per_insert: 0.0,
            tolerance: 0.0,
            max_samples_per_insert: 0.0,
            hold_warm_up: true,
        }
    }
}

#[derive(Clone, Debug)]
pub struct RateLimiter {
    cfg: RateLimiterConfig,
    inserted: u64,
    /// Update transitions sampled since training started.
    sampled: u64,
    /// Transitions inserted when the learner asked for its first update batch (`None`: warm-up).
    trained_from: Option<u64>,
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
        let max = cfg.max_samples_per_insert;
        if max != 0.0 && !(max >= cfg.samples_per_insert && max.is_finite()) {
            return Err(bad(
                "max_samples_per_insert",
                "must be 0 (a fixed ratio) or a number of at least samples_per_insert",
            ));
        }
        if max > 0.0 && cfg.samples_per_insert == 0.0 {
            return Err(bad(
                "max_samples_per_insert",
                "bounds a ratio: set samples_per_insert too",
            ));
        }
        if cfg.samples_per_insert > 0.0 && cfg.tolerance < cfg.samples_per_insert.max(1.0) {
            return Err(bad(
                "tolerance",
                "must be at least max(1, samples_per_insert), or neither side could ever move",
            ));
        }
        Ok(Self {
            cfg,
            inserted: 0,
            sampled: 0,
            trained_from: None,
        })
    }

    fn ratio_on(&self) -> bool {
        self.cfg.samples_per_insert > 0.0
    }

    /// `ratio × inserted − sampled` since training started (or would, now).
    fn drift(&self, ratio: f64, inserted: u64, sampled: u64) -> f64 {
        let base = self.trained_from.unwrap_or(self.inserted);
        inserted.saturating_sub(base) as f64 * ratio - sampled as f64
    }

    /// The ratio the learner may sample up to.
    fn max_ratio(&self) -> f64 {
        self.cfg
            .max_samples_per_insert
            .max(self.cfg.samples_per_insert)
    }

    /// Whether `n` more transitions may be sampled now, for `draw`.
    pub fn can_sample(&self, n: u64, draw: Draw) -> bool {
        if self.inserted < self.cfg.min_size {
            return false;
        }
        draw == Draw::Pretrain
            || !self.ratio_on()
            || self.drift(self.max_ratio(), self.inserted, self.sampled + n) >= -self.cfg.tolerance
    }

    /// Whether `n` more transitions may be inserted now. Inserts while the replay is below
    /// `min_size` are never held back, so it can always fill (sampling could not unblock them).
    /// With batched inserts the tolerance must cover `n × samples_per_insert`.
    pub fn can_insert(&self, n: u64) -> bool {
        if self.inserted < self.cfg.min_size {
            return true;
        }
        if self.trained_from.is_none() {
            return !self.cfg.hold_warm_up;
        }
        !self.ratio_on()
            || self.drift(self.cfg.samples_per_insert, self.inserted + n, self.sampled)
                <= self.cfg.tolerance
    }

    /// Counts `inserted` transitions as done, as for a replay restored from a snapshot: they
    /// are its warm-up, and the ratio starts again at the learner's next update batch.
    pub fn resume_at(&mut self, inserted: u64) {
        self.inserted = inserted;
    }

    pub fn inserted(&mut self, n: u64) {
        self.inserted += n;
    }

    pub fn sampled(&mut self, n: u64, draw: Draw) {
        if draw == Draw::Update {
            self.trained_from.get_or_insert(self.inserted);
            self.sampled += n;
        }
    }

    /// Transitions the replay had taken when training started (`None`: still warming up).
    pub fn trained_from(&self) -> Option<u64> {
        self.trained_from
    }

    /// Update transitions sampled per transition inserted since training started.
    pub fn samples_per_insert(&self) -> f64 {
        let since = self.inserted - self.trained_from.unwrap_or(self.inserted);
        self.sampled as f64 / since.max(1) as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limiter(min_size: u64, samples_per_insert: f64, tolerance: f64) -> RateLimiter {
        RateLimiter::new(RateLimiterConfig {
            min_size,
            samples_per_insert,
            tolerance,
            ..RateLimiterConfig::default()
        })
        .unwrap()
    }

    #[test]
    fn sampling_waits_for_the_minimum_size() {
        let mut r = limiter(100, 0.0, 0.0);
        r.inserted(99);
        assert!(!r.can_sample(1, Draw::Pretrain) && !r.can_sample(1, Draw::Update));
        r.inserted(1);
        assert!(
            r.can_sample(1_000_000, Draw::Update),
            "no ratio: only the minimum size"
        );
    }

    #[test]
    fn the_warm_up_holds_min_size_random_transitions_until_the_first_update() {
        let mut r = limiter(1000, 3.66, 4096.0);
        // One batch may cross min_size; then actors wait while OFENet pre-trains.
        assert!(r.can_insert(600));
        r.inserted(600);
        assert!(r.can_insert(600));
        r.inserted(600);
        for _ in 0..10_000 {
            assert!(r.can_sample(256, Draw::Pretrain));
            r.sampled(256, Draw::Pretrain);
            assert!(!r.can_insert(1), "inserts wait for the first update");
        }
        assert_eq!(r.trained_from(), None);
        // The first update batch starts the ratio at what the replay holds, with nothing owed.
        assert!(r.can_sample(256, Draw::Update));
        r.sampled(256, Draw::Update);
        assert_eq!(r.trained_from(), Some(1200));
        assert!(r.can_insert(70));
        // Without the hold (a replay that no learner samples) actors run on.
        let mut free = RateLimiter::new(RateLimiterConfig {
            hold_warm_up: false,
            ..r.cfg.clone()
        })
        .unwrap();
        free.inserted(5000);
        assert!(free.can_insert(1_000_000));
    }

    #[test]
    fn holds_the_ratio_within_the_tolerance_whoever_runs_ahead() {
        // A greedy learner (sample whenever allowed) against an actor that inserts in bursts.
        let (spi, tol) = (8.0, 512.0);
        let mut r = limiter(1000, spi, tol);
        let (mut ins, mut smp) = (0u64, 0u64);
        let mut base = None;
        for round in 0..10_000 {
            let burst = 1 + (round % 7) as u64 * 10;
            if r.can_insert(burst) {
                r.inserted(burst);
                ins += burst;
            }
            for _ in 0..50 {
                if r.can_sample(256, Draw::Update) {
                    base.get_or_insert(ins);
                    r.sampled(256, Draw::Update);
                    smp += 256;
                }
            }
            if let Some(base) = base {
                let drift = (ins - base) as f64 * spi - smp as f64;
                assert!(drift.abs() <= tol + 256.0 + spi * 70.0, "drift {drift}");
            }
        }
        let got = r.samples_per_insert();
        assert!((got - spi).abs() < 0.1, "samples per insert {got}");
        assert!(smp > 0 && ins > 1000);
    }

    #[test]
    fn a_tolerance_that_locks_both_sides_is_refused() {
        let err = RateLimiter::new(RateLimiterConfig {
            min_size: 10,
            samples_per_insert: 4.0,
            tolerance: 1.0,
            ..RateLimiterConfig::default()
        })
        .unwrap_err();
        assert!(err.to_string().contains("tolerance"), "{err}");
        for (spi, max) in [(4.0, 2.0), (0.0, 8.0), (4.0, f64::NAN)] {
            let err = RateLimiter::new(RateLimiterConfig {
                min_size: 10,
                samples_per_insert: spi,
                tolerance: 64.0,
                max_samples_per_insert: max,
                ..RateLimiterConfig::default()
            })
            .unwrap_err();
            assert!(err.to_string().contains("max_samples_per_insert"), "{err}");
        }
    }

    #[test]
    fn with_a_band_the_learner_runs_up_to_the_maximum_and_the_actors_keep_the_minimum() {
        let (spi, max, tol) = (1.0, 4.0, 64.0);
        let mut r = RateLimiter::new(RateLimiterConfig {
            min_size: 100,
            samples_per_insert: spi,
            tolerance: tol,
            max_samples_per_insert: max,
            ..RateLimiterConfig::default()
        })
        .unwrap();
        r.inserted(100);
        r.sampled(1, Draw::Update);
        // A slow env: 100 inserts, then the learner samples as long as it may.
        r.inserted(100);
        let mut smp = 1u64;
        while r.can_sample(1, Draw::Update) {
            r.sampled(1, Draw::Update);
            smp += 1;
        }
        assert_eq!(smp as f64, 100.0 * max + tol, "up to the maximum ratio");
        // A slow learner: the actors insert only while it keeps the minimum ratio.
        let mut ins = 0u64;
        while r.can_insert(1) {
            r.inserted(1);
            ins += 1;
        }
        let inserted = 100 + ins;
        assert_eq!(
            inserted as f64 * spi - smp as f64,
            tol,
            "held at the minimum"
        );
    }
}
