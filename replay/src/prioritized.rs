//! Proportional prioritized replay (Schaul et al. 2016, as used by Ape-X): slot `i` is drawn
//! with probability `P(i) = p_i^α / Σ_k p_k^α` and its loss is scaled by the importance weight
//! `w_i = (N · P(i))^-β / max_k w_k`, with β annealed linearly to 1.
//!
//! Every stored transition has a *key*: its insertion number. Keys go back to the learner with
//! a sample and come back with the new priorities; a key whose slot has been overwritten since
//! (FIFO eviction) no longer matches and its update is ignored, so a slow learner can never
//! re-prioritise a transition it did not see.

use crate::ReplayError;
use crate::storage::{Storage, Transitions};
use crate::tree::PriorityTree;
use apex_proto::TransitionBuf;
use apex_proto::wire::TransitionView;
use rand::Rng;
use serde::{Deserialize, Serialize};

/// Hyper-parameters of the prioritized replay; defaults are Ape-X's (Horgan et al. 2018).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PrioritizedConfig {
    /// Transitions kept; the oldest is evicted beyond it.
    pub capacity: usize,
    /// Priority exponent α (0 = uniform).
    pub alpha: f64,
    /// Initial importance-sampling exponent β.
    pub beta: f64,
    /// Sampled batches over which β rises linearly to 1 (0 = keep β fixed).
    pub beta_anneal_batches: u64,
    /// Added to every priority so no transition becomes unsampleable.
    pub eps: f64,
}

impl Default for PrioritizedConfig {
    fn default() -> Self {
        Self {
            capacity: 1_000_000,
            alpha: 0.6,
            beta: 0.4,
            beta_anneal_batches: 100_000,
            eps: 1e-6,
        }
    }
}

impl PrioritizedConfig {
    pub fn validate(&self) -> Result<(), ReplayError> {
        let bad = |key, reason: &str| {
            Err(ReplayError::BadConfig {
                key,
                reason: reason.to_string(),
            })
        };
        if self.capacity == 0 {
            return Err(ReplayError::ZeroCapacity);
        }
        if !(0.0..=1.0).contains(&self.alpha) {
            return bad("alpha", "must lie in [0, 1]");
        }
        if !(0.0..=1.0).contains(&self.beta) {
            return bad("beta", "must lie in [0, 1]");
        }
        if !(self.eps > 0.0 && self.eps.is_finite()) {
            return bad("eps", "must be a positive number");
        }
        Ok(())
    }
}

pub use apex_proto::PrioritizedBatch;

/// What a priority update did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct UpdateOutcome {
    pub applied: usize,
    /// Keys whose transition was evicted since it was sampled.
    pub stale: usize,
}

/// The priorities of a replay's rows and the clocks that go with them, as persistence keeps
/// them beside the rows (`segments.rs`): enough to give recovered rows their priorities back.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PriorityState {
    /// Key of the oldest row held; `scaled[i]` is the `p^α` of key `first_key + i`.
    pub first_key: u64,
    pub scaled: Vec<f32>,
    pub max_priority: f64,
    pub sampled_batches: u64,
}

/// How the rows of one store get their priorities.
enum Priorities<'a> {
    /// The largest seen so far.
    Max,
    /// Raw |TD errors|.
    Raw(&'a [f32]),
    /// `p^α` as the tree holds it, or `None` for the largest seen.
    Scaled(&'a [Option<f32>]),
}

pub struct PrioritizedReplay {
    pub(crate) cfg: PrioritizedConfig,
    pub(crate) storage: Storage,
    /// `p^α` per slot.
    pub(crate) tree: PriorityTree,
    /// Largest raw priority seen (1 before any): new transitions without one get it.
    pub(crate) max_priority: f64,
    /// The next key.
    pub(crate) inserted: u64,
    /// The key of slot 0's first row: 0, or where a recovered replay's oldest row was.
    key_base: u64,
    /// Slots held that hold no row: keys recovery found in no segment
    /// ([`PrioritizedReplay::restore_gap`]). Never sampled, not counted in `len`.
    empty: usize,
    /// β's annealing clock.
    pub(crate) sampled_batches: u64,
    // Scratch for the batched descent.
    targets: Vec<f64>,
    slots: Vec<usize>,
}

/// Empty slots written at a time by [`PrioritizedReplay::restore_gap`].
const GAP_CHUNK: usize = 4096;

impl PrioritizedReplay {
    /// Bytes a full replay of `capacity` takes (its records and its sum tree): what
    /// [`PrioritizedReplay::new`] checks against the memory available.
    pub fn bytes_when_full(capacity: usize, obs_dim: usize, act_dim: usize) -> u64 {
        crate::storage::bytes_when_full(capacity, obs_dim, act_dim, PriorityTree::bytes(capacity))
    }

    pub fn new(
        cfg: PrioritizedConfig,
        obs_dim: usize,
        act_dim: usize,
    ) -> Result<Self, ReplayError> {
        cfg.validate()?;
        Ok(Self {
            storage: Storage::new(
                cfg.capacity,
                obs_dim,
                act_dim,
                PriorityTree::bytes(cfg.capacity),
            )?,
            tree: PriorityTree::new(cfg.capacity),
            max_priority: 1.0,
            inserted: 0,
            key_base: 0,
            empty: 0,
            sampled_batches: 0,
            targets: Vec::new(),
            slots: Vec::new(),
            cfg,
        })
    }

    /// Rows held.
    pub fn len(&self) -> usize {
        self.storage.len - self.empty
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Transitions inserted since creation (evicted ones included); the next key.
    pub fn inserted(&self) -> u64 {
        self.inserted
    }

    /// An empty replay whose keys continue at `first_key`, with `state`'s clocks: what
    /// recovery refills with [`PrioritizedReplay::restore`].
    pub fn resumed(
        cfg: PrioritizedConfig,
        obs_dim: usize,
        act_dim: usize,
        first_key: u64,
        state: Option<&PriorityState>,
    ) -> Result<Self, ReplayError> {
        let mut r = Self::new(cfg, obs_dim, act_dim)?;
        (r.inserted, r.key_base) = (first_key, first_key);
        if let Some(s) = state {
            r.max_priority = s.max_priority;
            r.sampled_batches = s.sampled_batches;
        }
        Ok(r)
    }

    /// Stores recovered rows (checked: they come from disk) at the priorities `state` kept for
    /// their keys, else at their `initial` ones, else at the largest.
    pub fn restore(
        &mut self,
        rows: &Transitions,
        initial: Option<&[f32]>,
        state: Option<&PriorityState>,
    ) -> Result<u64, ReplayError> {
        self.storage.check_rows(rows)?;
        self.check_priorities(rows, initial)?;
        for (i, &v) in initial.unwrap_or(&[]).iter().enumerate() {
            Self::check_priority(i, v)?;
        }
        let first = self.inserted;
        let scaled: Vec<Option<f32>> = (0..rows.len())
            .map(|i| {
                let key = first + i as u64;
                let kept = state.and_then(|s| {
                    let at = key.checked_sub(s.first_key)?;
                    s.scaled.get(at as usize).copied()
                });
                let raw = initial.map(|p| p[i] as f64);
                kept.filter(|p| p.is_finite() && *p > 0.0)
                    .or_else(|| raw.map(|p| self.scaled(p) as f32))
            })
            .collect();
        Ok(self.store(rows, Priorities::Scaled(&scaled)))
    }

    /// Holds the next `n` keys as empty slots: keys recovery found no row for (a write that
    /// failed, a damaged chunk), so that the rows around them keep their keys, and with them
    /// their priorities and the learner's updates. FIFO eviction passes them as it does rows.
    /// Recovery's gaps are shorter than `capacity` (it restores the newest `capacity` keys).
    pub fn restore_gap(&mut self, n: u64) {
        let (d, a) = (self.storage.obs_dim, self.storage.act_dim);
        let mut zeros = TransitionBuf::default();
        let mut left = n as usize;
        while left > 0 {
            let start = self.storage.head;
            let m = left.min(self.storage.capacity - start).min(GAP_CHUNK);
            if zeros.len() != m {
                zeros = TransitionBuf::from_columns(
                    vec![0.0; m * d],
                    vec![0.0; m * a],
                    vec![0.0; m],
                    vec![0.0; m * d],
                    vec![0; m],
                    vec![0; m],
                );
            }
            self.count_overwritten(start, m);
            self.storage.push_rows(&zeros.rows());
            self.tree.clear_range(start, m);
            self.empty += m;
            left -= m;
        }
        self.inserted += n;
    }

    /// Takes the empty slots among `start..start + m` out of the count, before rows are
    /// written there: real rows always have a priority above 0 (ε).
    fn count_overwritten(&mut self, start: usize, m: usize) {
        if self.empty > 0 && self.storage.len == self.storage.capacity {
            let overwritten = (start..start + m)
                .filter(|&s| self.tree.get(s) == 0.0)
                .count();
            self.empty -= overwritten;
        }
    }

    /// The priorities of the rows held, oldest first, and the clocks.
    pub fn priority_state(&self) -> PriorityState {
        let n = self.storage.len as u64;
        let first_key = self.inserted - n;
        PriorityState {
            first_key,
            scaled: (first_key..self.inserted)
                .map(|k| self.tree.get(self.slot(k)) as f32)
                .collect(),
            max_priority: self.max_priority,
            sampled_batches: self.sampled_batches,
        }
    }

    /// The slot of a key held.
    pub(crate) fn slot(&self, key: u64) -> usize {
        ((key - self.key_base) % self.cfg.capacity as u64) as usize
    }

    /// β after `sampled_batches` draws: linear from `beta` to 1.
    pub fn beta(&self) -> f64 {
        let c = &self.cfg;
        if c.beta_anneal_batches == 0 {
            return c.beta;
        }
        let frac = (self.sampled_batches as f64 / c.beta_anneal_batches as f64).min(1.0);
        c.beta + (1.0 - c.beta) * frac
    }

    fn check_priority(index: usize, p: f32) -> Result<(), ReplayError> {
        if p.is_finite() && p >= 0.0 {
            Ok(())
        } else {
            Err(ReplayError::BadPriority { index, value: p })
        }
    }

    /// `(p + eps)^α` of a raw priority, noting the largest seen.
    fn scaled(&mut self, raw: f64) -> f64 {
        let p = raw + self.cfg.eps;
        self.max_priority = self.max_priority.max(p);
        // f32 pow is twice as fast and priorities carry no more precision than that.
        (p as f32).powf(self.cfg.alpha as f32) as f64
    }

    /// Stores `rows` at `priorities` (raw |TD errors|), or at the largest priority seen so far
    /// when `None`; all are validated before any is stored, so a batch is taken whole or not at
    /// all. Returns the key of the first row.
    pub fn insert_batch(
        &mut self,
        rows: &Transitions,
        priorities: Option<&[f32]>,
    ) -> Result<u64, ReplayError> {
        self.storage.check_rows(rows)?;
        self.check_priorities(rows, priorities)?;
        for (i, &v) in priorities.unwrap_or(&[]).iter().enumerate() {
            Self::check_priority(i, v)?;
        }
        Ok(self.store(rows, priorities.map_or(Priorities::Max, Priorities::Raw)))
    }

    /// Stores a transition batch as the wire decoder validated it (finite values, 0/1 flags,
    /// non-negative priorities): only its shape is checked against this replay, so the
    /// server's ingest path reads each value once.
    pub fn insert_view(&mut self, view: &TransitionView) -> Result<u64, ReplayError> {
        let b = view.batch();
        self.storage.check_shape(&b.rows)?;
        self.check_priorities(&b.rows, b.priority)?;
        let p = b.priority.map_or(Priorities::Max, Priorities::Raw);
        Ok(self.store(&b.rows, p))
    }

    fn check_priorities(
        &self,
        rows: &Transitions,
        priorities: Option<&[f32]>,
    ) -> Result<(), ReplayError> {
        match priorities {
            Some(p) if p.len() != rows.len() => Err(ReplayError::WrongLength {
                field: "priority",
                expected: rows.len(),
                got: p.len(),
            }),
            _ => Ok(()),
        }
    }

    /// Stores rows of a checked shape and value; returns the key of the first.
    fn store(&mut self, rows: &Transitions, priorities: Priorities) -> u64 {
        let (n, d, a) = (rows.len(), self.storage.obs_dim, self.storage.act_dim);
        let first = self.inserted;
        // The ring wraps at most once per `capacity` rows: copy in chunks that do not wrap.
        let mut done = 0;
        while done < n {
            let start = self.storage.head;
            let m = (n - done).min(self.storage.capacity - start);
            self.count_overwritten(start, m);
            self.storage.push_rows(&rows.slice(done, done + m, d, a));
            let largest = self.scaled(self.max_priority - self.cfg.eps);
            let scaled: Vec<f64> = match priorities {
                Priorities::Raw(p) => p[done..done + m]
                    .iter()
                    .map(|&x| self.scaled(x as f64))
                    .collect(),
                Priorities::Scaled(p) => p[done..done + m]
                    .iter()
                    .map(|x| x.map_or(largest, f64::from))
                    .collect(),
                Priorities::Max => vec![largest; m],
            };
            self.tree.set_range(start, scaled.into_iter());
            done += m;
        }
        self.inserted += n as u64;
        first
    }

    /// Draws `n` transitions proportionally to their priorities (stratified: one draw in each
    /// of `n` equal slices of the total mass) into `out`, reusing its allocations.
    pub fn sample(
        &mut self,
        n: usize,
        rng: &mut impl Rng,
        out: &mut PrioritizedBatch,
    ) -> Result<(), ReplayError> {
        let len = self.len();
        if len == 0 || n == 0 {
            return Err(ReplayError::TooFew { want: n, len });
        }
        let total = self.tree.total();
        let slice = total / n as f64;
        self.targets.clear();
        self.targets
            .extend((0..n).map(|i| (i as f64 + rng.random::<f64>()) * slice));
        self.tree.find_all(&mut self.targets, &mut self.slots);
        let beta = self.beta();
        // w_i / max_k w_k = (p_i / p_min)^-β: N and the total cancel.
        let p_min = self.tree.min();
        out.weights.clear();
        out.weights.extend(
            self.slots
                .iter()
                .map(|&s| ((self.tree.get(s) / p_min) as f32).powf(-beta as f32)),
        );
        // Slot s holds the newest key whose offset from the base is congruent to s.
        let (cap, newest, base) = (self.cfg.capacity as u64, self.inserted - 1, self.key_base);
        out.keys.clear();
        out.keys.extend(self.slots.iter().map(|&s| {
            let s = s as u64;
            newest - ((newest - base) % cap + cap - s) % cap
        }));
        self.storage.gather_prefetched(&self.slots, &mut out.batch);
        out.beta = beta;
        self.sampled_batches += 1;
        Ok(())
    }

    /// Sets new raw priorities (|TD error|) for sampled keys. Keys of transitions evicted since
    /// are counted as stale and ignored; a non-finite or negative priority rejects the whole
    /// update before anything changes.
    pub fn update_priorities(
        &mut self,
        keys: &[u64],
        priorities: &[f32],
    ) -> Result<UpdateOutcome, ReplayError> {
        if keys.len() != priorities.len() {
            return Err(ReplayError::WrongLength {
                field: "priorities",
                expected: keys.len(),
                got: priorities.len(),
            });
        }
        for (i, &p) in priorities.iter().enumerate() {
            Self::check_priority(i, p)?;
        }
        let mut slots = std::mem::take(&mut self.slots);
        let mut values = std::mem::take(&mut self.targets);
        slots.clear();
        values.clear();
        for (&key, &p) in keys.iter().zip(priorities) {
            // An empty slot stays empty: its key was sampled from the replay before a crash.
            if key < self.inserted
                && self.inserted - key <= self.storage.len as u64
                && self.tree.get(self.slot(key)) > 0.0
            {
                slots.push(self.slot(key));
                values.push(self.scaled(p as f64));
            }
        }
        self.tree.set(&slots, values.iter().copied());
        let outcome = UpdateOutcome {
            applied: slots.len(),
            stale: keys.len() - slots.len(),
        };
        (self.slots, self.targets) = (slots, values);
        Ok(outcome)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand::rngs::StdRng;

    fn cfg(capacity: usize, alpha: f64, beta: f64) -> PrioritizedConfig {
        PrioritizedConfig {
            capacity,
            alpha,
            beta,
            beta_anneal_batches: 0,
            eps: 1e-6,
        }
    }

    /// Row `i` carries `i` in every column, so a sampled row tells which insertion it was.
    fn insert_n(r: &mut PrioritizedReplay, n: usize, priority: impl Fn(usize) -> Option<f32>) {
        for i in 0..n {
            let x = r.inserted() as f32;
            let t = Transitions {
                obs: &[x, x],
                action: &[x],
                reward: &[x],
                next_obs: &[x + 1.0, x + 1.0],
                terminated: &[0],
                truncated: &[0],
            };
            let p = priority(i).map(|p| [p]);
            r.insert_batch(&t, p.as_ref().map(|p| &p[..])).unwrap();
        }
    }

    fn frequencies(r: &mut PrioritizedReplay, draws: usize) -> Vec<f64> {
        let mut counts = vec![0f64; r.len()];
        let mut out = PrioritizedBatch::default();
        let mut rng = StdRng::seed_from_u64(7);
        for _ in 0..draws / 100 {
            r.sample(100, &mut rng, &mut out).unwrap();
            for &k in &out.keys {
                counts[k as usize] += 1.0;
            }
        }
        counts
    }

    fn chi_square(counts: &[f64], probs: &[f64]) -> f64 {
        let n: f64 = counts.iter().sum();
        counts
            .iter()
            .zip(probs)
            .map(|(c, p)| (c - n * p).powi(2) / (n * p))
            .sum()
    }

    #[test]
    fn sampling_frequencies_follow_priorities_to_the_alpha() {
        // 99.9th percentile of chi-square with 4 dof: 18.47.
        for alpha in [1.0, 0.6] {
            let mut r = PrioritizedReplay::new(cfg(8, alpha, 0.4), 2, 1).unwrap();
            let pri = [1.0f32, 2.0, 3.0, 4.0, 10.0];
            insert_n(&mut r, 5, |i| Some(pri[i]));
            let scaled: Vec<f64> = pri.iter().map(|&p| (p as f64).powf(alpha)).collect();
            let total: f64 = scaled.iter().sum();
            let probs: Vec<f64> = scaled.iter().map(|p| p / total).collect();
            let counts = frequencies(&mut r, 50_000);
            let chi2 = chi_square(&counts, &probs);
            assert!(
                chi2 < 18.47,
                "alpha {alpha}: chi2 {chi2}, counts {counts:?}"
            );
        }
    }

    #[test]
    fn rows_keys_and_weights_belong_together() {
        let mut r = PrioritizedReplay::new(cfg(16, 0.6, 0.5), 2, 1).unwrap();
        insert_n(&mut r, 10, |i| Some(0.5 + i as f32));
        let mut out = PrioritizedBatch::default();
        r.sample(64, &mut StdRng::seed_from_u64(1), &mut out)
            .unwrap();
        let p = |k: u64| (0.5 + k as f64 + 1e-6).powf(0.6);
        let p_min = p(0);
        for (j, &k) in out.keys.iter().enumerate() {
            let x = k as f32;
            assert_eq!(out.batch.reward[j], x);
            assert_eq!(&out.batch.obs[2 * j..2 * j + 2], &[x, x]);
            // w = (N P(i))^-β / max w = (p_i / p_min)^-β
            let want = (p(k) / p_min).powf(-0.5) as f32;
            assert!(
                (out.weights[j] - want).abs() < 1e-6,
                "{} vs {want}",
                out.weights[j]
            );
        }
        assert!(out.weights.iter().all(|&w| w > 0.0 && w <= 1.0));
    }

    #[test]
    fn beta_anneals_linearly_to_one() {
        let mut r = PrioritizedReplay::new(
            PrioritizedConfig {
                beta_anneal_batches: 4,
                ..cfg(8, 0.6, 0.4)
            },
            2,
            1,
        )
        .unwrap();
        insert_n(&mut r, 3, |_| None);
        let mut out = PrioritizedBatch::default();
        let mut rng = StdRng::seed_from_u64(0);
        let mut betas = Vec::new();
        for _ in 0..6 {
            r.sample(2, &mut rng, &mut out).unwrap();
            betas.push(out.beta);
        }
        let want = [0.4, 0.55, 0.7, 0.85, 1.0, 1.0];
        for (b, w) in betas.iter().zip(want) {
            assert!((b - w).abs() < 1e-12, "{betas:?}");
        }
    }

    #[test]
    fn eviction_is_fifo_and_keys_stay_with_their_rows() {
        let mut r = PrioritizedReplay::new(cfg(4, 0.6, 0.4), 2, 1).unwrap();
        insert_n(&mut r, 10, |_| None);
        assert_eq!((r.len(), r.inserted()), (4, 10));
        let mut out = PrioritizedBatch::default();
        r.sample(400, &mut StdRng::seed_from_u64(3), &mut out)
            .unwrap();
        for (j, &k) in out.keys.iter().enumerate() {
            assert!((6..10).contains(&k), "key {k} was evicted");
            assert_eq!(out.batch.reward[j], k as f32);
        }
    }

    #[test]
    fn updates_for_evicted_keys_are_ignored() {
        let mut r = PrioritizedReplay::new(cfg(4, 1.0, 0.4), 2, 1).unwrap();
        insert_n(&mut r, 4, |_| Some(1.0));
        let mut out = PrioritizedBatch::default();
        r.sample(4, &mut StdRng::seed_from_u64(0), &mut out)
            .unwrap();
        let sampled = out.keys.clone();
        // While the learner computes, two new transitions overwrite keys 0 and 1.
        insert_n(&mut r, 2, |_| Some(1.0));
        let outcome = r
            .update_priorities(&sampled, &vec![100.0; sampled.len()])
            .unwrap();
        let stale = sampled.iter().filter(|&&k| k < 2).count();
        assert_eq!(outcome.stale, stale);
        assert_eq!(outcome.applied, sampled.len() - stale);
        // The new rows in slots 0 and 1 kept their own priority.
        assert!((r.tree.get(0) - 1.0).abs() < 1e-5 && (r.tree.get(1) - 1.0).abs() < 1e-5);
        assert_eq!(
            r.update_priorities(&[99], &[1.0]).unwrap().stale,
            1,
            "never inserted"
        );
    }

    #[test]
    fn new_transitions_get_the_largest_priority_seen() {
        let mut r = PrioritizedReplay::new(cfg(8, 1.0, 0.4), 2, 1).unwrap();
        insert_n(&mut r, 2, |_| None);
        assert!(
            (r.tree.get(0) - 1.0).abs() < 1e-12,
            "max priority starts at 1"
        );
        r.update_priorities(&[1], &[5.0]).unwrap();
        insert_n(&mut r, 1, |_| None);
        assert!((r.tree.get(2) - 5.0).abs() < 1e-5);
    }

    #[test]
    fn bad_priorities_and_rows_change_nothing() {
        let mut r = PrioritizedReplay::new(cfg(8, 0.6, 0.4), 2, 1).unwrap();
        insert_n(&mut r, 2, |_| Some(1.0));
        let before = r.tree.total();
        for bad in [f32::NAN, -1.0, f32::INFINITY] {
            let err = r.update_priorities(&[0, 1], &[2.0, bad]).unwrap_err();
            assert!(
                matches!(err, ReplayError::BadPriority { index: 1, .. }),
                "{err}"
            );
        }
        assert_eq!(r.tree.total(), before);
        let rows = Transitions {
            obs: &[0.0, 0.0, 1.0, f32::NAN],
            action: &[0.0, 1.0],
            reward: &[0.0, 1.0],
            next_obs: &[0.0; 4],
            terminated: &[0, 1],
            truncated: &[0, 0],
        };
        let err = r.insert_batch(&rows, None).unwrap_err();
        assert_eq!(
            err,
            ReplayError::NotFinite {
                field: "obs",
                index: 3
            }
        );
        let short = Transitions {
            terminated: &[0],
            ..rows
        };
        assert!(r.insert_batch(&short, None).is_err());
        assert_eq!((r.len(), r.inserted()), (2, 2), "a bad batch stores no row");
        assert!(PrioritizedReplay::new(cfg(8, 1.5, 0.4), 2, 1).is_err());
    }

    #[test]
    fn batches_insert_whole_with_their_priorities() {
        let mut r = PrioritizedReplay::new(cfg(8, 1.0, 0.4), 1, 1).unwrap();
        let rows = Transitions {
            obs: &[0.0, 1.0, 2.0],
            action: &[0.0, 1.0, 2.0],
            reward: &[0.0, 1.0, 2.0],
            next_obs: &[1.0, 2.0, 3.0],
            terminated: &[0, 0, 1],
            truncated: &[0; 3],
        };
        assert_eq!(r.insert_batch(&rows, Some(&[0.0, 3.0, 1.0])).unwrap(), 0);
        assert_eq!(r.insert_batch(&rows, None).unwrap(), 3);
        assert_eq!(r.len(), 6);
        assert!(
            (r.tree.get(3) - 3.0).abs() < 1e-5,
            "max priority after the first batch"
        );
        let mut out = PrioritizedBatch::default();
        r.sample(50, &mut StdRng::seed_from_u64(0), &mut out)
            .unwrap();
        for (j, &k) in out.keys.iter().enumerate() {
            assert_eq!(out.batch.done[j], if k % 3 == 2 { 1.0 } else { 0.0 });
        }
    }
}
