//! FIFO storage of transitions, shared by the uniform and the prioritized replay.
//!
//! One transition is one contiguous record `[obs | action | reward | next_obs | done]`
//! (`2·obs_dim + act_dim + 2` f32s), so sampling a row reads a run of adjacent cache lines on
//! one page instead of five scattered columns: random row reads are what sampling does.

use crate::ReplayError;

pub use apex_proto::{Batch, Transitions};

/// A ring of `capacity` records, grown on demand (a 1M-capacity buffer for a short run costs
/// only what it holds).
pub(crate) struct Storage {
    pub(crate) capacity: usize,
    pub(crate) obs_dim: usize,
    pub(crate) act_dim: usize,
    data: Vec<f32>,
    pub(crate) len: usize,
    /// Slot the next push overwrites once full.
    pub(crate) head: usize,
}

pub(crate) fn check(field: &'static str, x: &[f32], expected: usize) -> Result<(), ReplayError> {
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

impl Storage {
    /// Refused when `capacity` records and the `index_bytes` the caller keeps beside them would
    /// not fit in the memory available now: the records grow on demand, so the OOM killer would
    /// otherwise find out hours into a run, and take the run with it.
    pub(crate) fn new(
        capacity: usize,
        obs_dim: usize,
        act_dim: usize,
        index_bytes: u64,
    ) -> Result<Self, ReplayError> {
        if capacity == 0 {
            return Err(ReplayError::ZeroCapacity);
        }
        let record = record_bytes(obs_dim, act_dim);
        let need = bytes_when_full(capacity, obs_dim, act_dim, index_bytes);
        if let Some(available) = crate::memory::available()
            && need > available
        {
            return Err(ReplayError::TooLarge {
                capacity,
                record,
                need,
                available,
            });
        }
        Ok(Self {
            capacity,
            obs_dim,
            act_dim,
            data: Vec::new(),
            len: 0,
            head: 0,
        })
    }

    fn stride(&self) -> usize {
        record_len(self.obs_dim, self.act_dim)
    }

    /// The first column of `rows` with the wrong length for this storage's dims.
    pub(crate) fn check_shape(&self, rows: &Transitions) -> Result<(), ReplayError> {
        match rows.mismatch(self.obs_dim, self.act_dim) {
            Some((field, expected, got)) => Err(ReplayError::WrongLength {
                field,
                expected,
                got,
            }),
            None => Ok(()),
        }
    }

    /// Shape and values: every float finite. All of a batch is checked before any row is
    /// stored, so a batch is taken whole or not at all.
    pub(crate) fn check_rows(&self, rows: &Transitions) -> Result<(), ReplayError> {
        self.check_shape(rows)?;
        for (field, col) in [
            ("obs", rows.obs),
            ("action", rows.action),
            ("reward", rows.reward),
            ("next_obs", rows.next_obs),
        ] {
            check(field, col, col.len())?;
        }
        Ok(())
    }

    /// Stores checked rows from `head` on, evicting the oldest at capacity.
    pub(crate) fn push_rows(&mut self, rows: &Transitions) {
        let (d, a, w, n) = (self.obs_dim, self.act_dim, self.stride(), rows.len());
        if self.len < self.capacity {
            self.data
                .reserve(n.min(self.capacity - self.len) * self.stride());
        }
        for i in 0..n {
            let slot = self.head;
            if slot == self.len {
                // Still filling: head == len.
                self.data.resize((slot + 1) * w, 0.0);
                self.len += 1;
            }
            let r = &mut self.data[slot * w..(slot + 1) * w];
            r[..d].copy_from_slice(&rows.obs[i * d..(i + 1) * d]);
            r[d..d + a].copy_from_slice(&rows.action[i * a..(i + 1) * a]);
            r[d + a] = rows.reward[i];
            r[d + a + 1..2 * d + a + 1].copy_from_slice(&rows.next_obs[i * d..(i + 1) * d]);
            r[2 * d + a + 1] = if rows.terminated[i] != 0 { 1.0 } else { 0.0 };
            self.head = (slot + 1) % self.capacity;
        }
    }

    /// Copies the rows at `slots` into `out`, reusing its allocations.
    pub(crate) fn gather(&self, slots: impl ExactSizeIterator<Item = usize>, out: &mut Batch) {
        let (d, a, w) = (self.obs_dim, self.act_dim, self.stride());
        out.n = slots.len();
        for v in [
            &mut out.obs,
            &mut out.action,
            &mut out.reward,
            &mut out.next_obs,
            &mut out.done,
        ] {
            v.clear();
        }
        for i in slots {
            let r = &self.data[i * w..(i + 1) * w];
            out.obs.extend_from_slice(&r[..d]);
            out.action.extend_from_slice(&r[d..d + a]);
            out.reward.push(r[d + a]);
            out.next_obs.extend_from_slice(&r[d + a + 1..2 * d + a + 1]);
            out.done.push(r[2 * d + a + 1]);
        }
    }

    /// [`Storage::gather`] for random slots: every record's loads start before the first copy,
    /// so the copies find them in cache instead of waiting on each miss in turn.
    pub(crate) fn gather_prefetched(&self, slots: &[usize], out: &mut Batch) {
        let w = self.stride();
        for &i in slots {
            for line in self.data[i * w..(i + 1) * w].chunks(16) {
                crate::prefetch(line);
            }
        }
        self.gather(slots.iter().copied(), out);
    }

    /// Every stored row in slot order, as columns (for snapshots).
    pub(crate) fn columns(&self) -> Batch {
        let mut out = Batch::default();
        self.gather(0..self.len, &mut out);
        out
    }

    /// Storage holding `cols` in slot order, `head` the next slot to overwrite.
    pub(crate) fn from_columns(
        capacity: usize,
        obs_dim: usize,
        act_dim: usize,
        cols: &Batch,
        head: usize,
    ) -> Result<Self, ReplayError> {
        let mut s = Self::new(capacity, obs_dim, act_dim, 0)?;
        let terminated: Vec<u8> = cols.done.iter().map(|&x| (x != 0.0) as u8).collect();
        s.push_rows(&Transitions {
            obs: &cols.obs,
            action: &cols.action,
            reward: &cols.reward,
            next_obs: &cols.next_obs,
            terminated: &terminated,
            // Not stored: a snapshot has none to give back.
            truncated: &vec![0; cols.n],
        });
        s.head = head;
        Ok(s)
    }
}

/// f32s in one record `[obs | action | reward | next_obs | done]`.
fn record_len(obs_dim: usize, act_dim: usize) -> usize {
    2 * obs_dim + act_dim + 2
}

pub(crate) fn record_bytes(obs_dim: usize, act_dim: usize) -> u64 {
    (record_len(obs_dim, act_dim) * size_of::<f32>()) as u64
}

/// Bytes of `capacity` records and the `index_bytes` kept beside them.
pub(crate) fn bytes_when_full(
    capacity: usize,
    obs_dim: usize,
    act_dim: usize,
    index_bytes: u64,
) -> u64 {
    (capacity as u64)
        .saturating_mul(record_bytes(obs_dim, act_dim))
        .saturating_add(index_bytes)
}

/// One transition as a one-row batch (tests write rows one at a time).
#[cfg(test)]
pub(crate) fn row<'a>(
    obs: &'a [f32],
    action: &'a [f32],
    reward: &'a [f32],
    next_obs: &'a [f32],
    terminated: bool,
) -> Transitions<'a> {
    Transitions {
        obs,
        action,
        reward,
        next_obs,
        terminated: if terminated { &[1] } else { &[0] },
        truncated: &[0],
    }
}
