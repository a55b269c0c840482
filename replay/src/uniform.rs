use rand::Rng;

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ReplayError {
    #[error("{field} has length {got}, expected {expected}")]
    WrongLength {
        field: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("{field} holds a non-finite value at {index}; the transition was not stored")]
    NotFinite { field: &'static str, index: usize },
    #[error("cannot sample {want} transitions from a buffer holding {len}")]
    TooFew { want: usize, len: usize },
    #[error("capacity must be positive")]
    ZeroCapacity,
}

/// A sampled minibatch, columnar and row-major: `obs` is `n × obs_dim`, and so on.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Batch {
    pub n: usize,
    pub obs: Vec<f32>,
    pub action: Vec<f32>,
    pub reward: Vec<f32>,
    pub next_obs: Vec<f32>,
    /// 1.0 where the episode terminated (no bootstrap), else 0.0. Truncation is not stored.
    pub done: Vec<f32>,
}

/// Fixed-capacity FIFO ring of transitions, sampled uniformly with replacement.
pub struct ReplayBuffer {
    pub(crate) capacity: usize,
    pub(crate) obs_dim: usize,
    pub(crate) act_dim: usize,
    pub(crate) obs: Vec<f32>,
    pub(crate) action: Vec<f32>,
    pub(crate) reward: Vec<f32>,
    pub(crate) next_obs: Vec<f32>,
    pub(crate) done: Vec<f32>,
    pub(crate) len: usize,
    /// Slot the next push overwrites once full.
    pub(crate) head: usize,
}

fn check(field: &'static str, x: &[f32], expected: usize) -> Result<(), ReplayError> {
    if x.len() != expected {
        return Err(ReplayError::WrongLength {
            field,
            expected,
            got: x.len(),
        });
    }
    match x.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(ReplayError::NotFinite { field, index }),
        None => Ok(()),
    }
}

impl ReplayBuffer {
    pub fn new(capacity: usize, obs_dim: usize, act_dim: usize) -> Result<Self, ReplayError> {
        if capacity == 0 {
            return Err(ReplayError::ZeroCapacity);
        }
        // Grown on demand: a 1M-capacity buffer for a short run costs only what it holds.
        Ok(Self {
            capacity,
            obs_dim,
            act_dim,
            obs: Vec::new(),
            action: Vec::new(),
            reward: Vec::new(),
            next_obs: Vec::new(),
            done: Vec::new(),
            len: 0,
            head: 0,
        })
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Stored observations in storage order, `len × obs_dim`.
    pub fn observations(&self) -> &[f32] {
        &self.obs
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Stores one transition, evicting the oldest at capacity. Nothing is stored unless every
    /// field has the right length and only finite numbers.
    pub fn push(
        &mut self,
        obs: &[f32],
        action: &[f32],
        reward: f32,
        next_obs: &[f32],
        terminated: bool,
    ) -> Result<(), ReplayError> {
        check("obs", obs, self.obs_dim)?;
        check("action", action, self.act_dim)?;
        check("reward", &[reward], 1)?;
        check("next_obs", next_obs, self.obs_dim)?;
        let done = if terminated { 1.0 } else { 0.0 };
        if self.len < self.capacity {
            self.obs.extend_from_slice(obs);
            self.action.extend_from_slice(action);
            self.reward.push(reward);
            self.next_obs.extend_from_slice(next_obs);
            self.done.push(done);
            self.len += 1;
        } else {
            let (i, d, a) = (self.head, self.obs_dim, self.act_dim);
            self.obs[i * d..(i + 1) * d].copy_from_slice(obs);
            self.action[i * a..(i + 1) * a].copy_from_slice(action);
            self.reward[i] = reward;
            self.next_obs[i * d..(i + 1) * d].copy_from_slice(next_obs);
            self.done[i] = done;
        }
        self.head = (self.head + 1) % self.capacity;
        Ok(())
    }

    /// Draws `n` transitions uniformly (with replacement) into `out`, reusing its allocations.
    pub fn sample(&self, n: usize, rng: &mut impl Rng, out: &mut Batch) -> Result<(), ReplayError> {
        if self.len == 0 || n == 0 {
            return Err(ReplayError::TooFew {
                want: n,
                len: self.len,
            });
        }
        let (d, a) = (self.obs_dim, self.act_dim);
        out.n = n;
        for v in [
            &mut out.obs,
            &mut out.action,
            &mut out.reward,
            &mut out.next_obs,
            &mut out.done,
        ] {
            v.clear();
        }
        for _ in 0..n {
            let i = rng.random_range(0..self.len);
            out.obs.extend_from_slice(&self.obs[i * d..(i + 1) * d]);
            out.action
                .extend_from_slice(&self.action[i * a..(i + 1) * a]);
            out.reward.push(self.reward[i]);
            out.next_obs
                .extend_from_slice(&self.next_obs[i * d..(i + 1) * d]);
            out.done.push(self.done[i]);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand::rngs::StdRng;

    fn filled(cap: usize, n: usize) -> ReplayBuffer {
        let mut r = ReplayBuffer::new(cap, 2, 1).unwrap();
        for i in 0..n {
            let x = i as f32;
            r.push(&[x, x], &[x], x, &[x + 1.0, x + 1.0], i.is_multiple_of(7))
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
            r.push(&[0.0], &[0.0], 0.0, &[0.0, 0.0], false),
            Err(ReplayError::WrongLength { field: "obs", .. })
        ));
        assert!(matches!(
            r.push(&[0.0, 0.0], &[f32::NAN], 0.0, &[0.0, 0.0], false),
            Err(ReplayError::NotFinite {
                field: "action",
                ..
            })
        ));
        assert!(matches!(
            r.push(&[0.0, 0.0], &[0.0], f32::INFINITY, &[0.0, 0.0], false),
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
}
