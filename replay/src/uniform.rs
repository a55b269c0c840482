use crate::storage::{Storage, Transitions};
use crate::{Batch, ReplayError};
use rand::Rng;

/// Fixed-capacity FIFO ring of transitions, sampled uniformly with replacement.
pub struct ReplayBuffer {
    pub(crate) storage: Storage,
}

impl ReplayBuffer {
    pub fn new(capacity: usize, obs_dim: usize, act_dim: usize) -> Result<Self, ReplayError> {
        Ok(Self {
            storage: Storage::new(capacity, obs_dim, act_dim, 0)?,
        })
    }

    pub fn len(&self) -> usize {
        self.storage.len
    }

    pub fn is_empty(&self) -> bool {
        self.storage.len == 0
    }

    /// The observations of the first `rows` stored transitions (storage order), row-major.
    pub fn first_observations(&self, rows: usize) -> Vec<f32> {
        let mut out = Batch::default();
        self.storage.gather(0..rows.min(self.storage.len), &mut out);
        out.obs
    }

    pub fn capacity(&self) -> usize {
        self.storage.capacity
    }

    /// Stores `rows`, evicting the oldest at capacity. Nothing is stored unless every column
    /// has the right length and only finite numbers.
    pub fn insert_batch(&mut self, rows: &Transitions) -> Result<(), ReplayError> {
        self.storage.check_rows(rows)?;
        self.storage.push_rows(rows);
        Ok(())
    }

    /// Draws `n` transitions uniformly (with replacement) into `out`, reusing its allocations.
    pub fn sample(&self, n: usize, rng: &mut impl Rng, out: &mut Batch) -> Result<(), ReplayError> {
        let len = self.storage.len;
        if len == 0 || n == 0 {
            return Err(ReplayError::TooFew { want: n, len });
        }
        self.storage
            .gather((0..n).map(|_| rng.random_range(0..len)), out);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::storage::row;
    use rand::SeedableRng;
    use rand::rngs::StdRng;

    fn filled(cap: usize, n: usize) -> ReplayBuffer {
        let mut r = ReplayBuffer::new(cap, 2, 1).unwrap();
        for i in 0..n {
            let x = i as f32;
            r.insert_batch(&row(
                &[x, x],
                &[x],
                &[x],
                &[x + 1.0, x + 1.0],
                i.is_multiple_of(7),
            ))
            .unwrap();
        }
        r
    }

    #[test]
    fn evicts_the_oldest_at_capacity() {
        let r = filled(10, 25);
        assert_eq!(r.len(), 10);
        let mut b = Batch::default();
        r.sample(2000, &mut StdRng::seed_from_u64(0), &mut b)
            .unwrap();
        let min = b.reward.iter().cloned().fold(f32::INFINITY, f32::min);
        let max = b.reward.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
        assert_eq!((min, max), (15.0, 24.0), "only the newest 10 remain");
    }

    #[test]
    fn rows_stay_aligned_across_columns() {
        let r = filled(100, 100);
        let mut b = Batch::default();
        r.sample(64, &mut StdRng::seed_from_u64(1), &mut b).unwrap();
        for k in 0..64 {
            let x = b.reward[k];
            assert_eq!(&b.obs[2 * k..2 * k + 2], &[x, x]);
            assert_eq!(b.action[k], x);
            assert_eq!(b.next_obs[2 * k], x + 1.0);
            assert_eq!(
                b.done[k],
                if (x as usize).is_multiple_of(7) {
                    1.0
                } else {
                    0.0
                }
            );
        }
    }

    #[test]
    fn sampling_is_uniform() {
        // chi-square over 10 equally likely slots, 9 dof: 99.9th percentile is 27.9.
        let r = filled(10, 10);
        let mut b = Batch::default();
        r.sample(20_000, &mut StdRng::seed_from_u64(2), &mut b)
            .unwrap();
        let mut counts = [0f64; 10];
        for &x in &b.reward {
            counts[x as usize] += 1.0;
        }
        let chi2: f64 = counts.iter().map(|c| (c - 2000.0).powi(2) / 2000.0).sum();
        assert!(chi2 < 27.9, "chi2 = {chi2}");
    }

    #[test]
    fn rejects_bad_transitions_without_storing_them() {
        let mut r = ReplayBuffer::new(4, 2, 1).unwrap();
        assert!(matches!(
            r.insert_batch(&row(&[0.0], &[0.0], &[0.0], &[0.0, 0.0], false)),
            Err(ReplayError::WrongLength { field: "obs", .. })
        ));
        assert!(matches!(
            r.insert_batch(&row(&[0.0, 0.0], &[f32::NAN], &[0.0], &[0.0, 0.0], false)),
            Err(ReplayError::NotFinite {
                field: "action",
                ..
            })
        ));
        assert!(matches!(
            r.insert_batch(&row(
                &[0.0, 0.0],
                &[0.0],
                &[f32::INFINITY],
                &[0.0, 0.0],
                false
            )),
            Err(ReplayError::NotFinite {
                field: "reward",
                ..
            })
        ));
        assert_eq!(r.len(), 0);
        let mut b = Batch::default();
        assert!(r.sample(1, &mut StdRng::seed_from_u64(0), &mut b).is_err());
        assert_eq!(
            ReplayBuffer::new(0, 1, 1).err(),
            Some(ReplayError::ZeroCapacity)
        );
    }

    #[test]
    fn a_capacity_beyond_the_machines_memory_is_refused_with_the_numbers() {
        // 10^12 HalfCheetah transitions: 168 TB.
        let err = ReplayBuffer::new(1_000_000_000_000, 17, 6).err();
        let Some(ReplayError::TooLarge { record, need, .. }) = &err else {
            panic!("expected TooLarge, got {err:?}");
        };
        assert_eq!((*record, *need), (168, 168_000_000_000_000));
        let msg = err.as_ref().map(|e| e.to_string()).unwrap_or_default();
        assert!(
            msg.contains("capacity 1000000000000") && msg.contains("MiB"),
            "{msg}"
        );
        // A prioritized replay counts its tree too.
        let cfg = crate::PrioritizedConfig {
            capacity: 1 << 40,
            ..Default::default()
        };
        assert!(matches!(
            crate::PrioritizedReplay::new(cfg, 3, 1),
            Err(ReplayError::TooLarge { need, .. }) if need > (1u64 << 40) * (36 + 16)
        ));
        // What fits is not refused, and costs nothing until it is filled.
        assert!(ReplayBuffer::new(1_000_000, 17, 6).is_ok());
    }
}
