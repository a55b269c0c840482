//! FIFO storage of transitions, shared by the uniform and the prioritized replay.
//!
//! One transition is one contiguous record `[obs | action | reward | next_obs | done]`
//! (`2·obs_dim + act_dim + 2` f32s), so sampling a row reads a run of adjacent cache lines on
//! one page instead of five scattered columns: random row reads are what sampling does.

use crate::ReplayError;

pub use apex_proto::Batch;

/// One transition, borrowed.
pub struct Transition<'a> {
    pub obs: &'a [f32],
    pub action: &'a [f32],
    pub reward: f32,
    pub next_obs: &'a [f32],
    pub terminated: bool,
}

/// `n` transitions as borrowed columns, e.g. straight from a decoded message.
#[derive(Clone, Copy)]
pub struct Rows<'a> {
    pub obs: &'a [f32],
    pub action: &'a [f32],
    pub reward: &'a [f32],
    pub next_obs: &'a [f32],
    /// Non-zero where the episode terminated.
    pub terminated: &'a [u8],
}

impl<'a> Rows<'a> {
    pub(crate) fn slice(&self, from: usize, to: usize, obs_dim: usize, act_dim: usize) -> Rows<'a> {
        Rows {
            obs: &self.obs[from * obs_dim..to * obs_dim],
            action: &self.action[from * act_dim..to * act_dim],
            reward: &self.reward[from..to],
            next_obs: &self.next_obs[from * obs_dim..to * obs_dim],
            terminated: &self.terminated[from..to],
        }
    }
}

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
    pub(crate) fn new(
        capacity: usize,
        obs_dim: usize,
        act_dim: usize,
    ) -> Result<Self, ReplayError> {
        if capacity == 0 {
            return Err(ReplayError::ZeroCapacity);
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
        2 * self.obs_dim + self.act_dim + 2
    }

    pub(crate) fn validate(&self, t: &Transition) -> Result<(), ReplayError> {
        check("obs", t.obs, self.obs_dim)?;
        check("action", t.action, self.act_dim)?;
        check("reward", &[t.reward], 1)?;
        check("next_obs", t.next_obs, self.obs_dim)
    }

    /// Stores a validated transition, evicting the oldest at capacity; returns its slot.
    pub(crate) fn push_unchecked(&mut self, t: &Transition) -> usize {
        let (d, a, w, slot) = (self.obs_dim, self.act_dim, self.stride(), self.head);
        if slot == self.len {
            // Still filling: head == len.
            self.data.resize((slot + 1) * w, 0.0);
            self.len += 1;
        }
        let r = &mut self.data[slot * w..(slot + 1) * w];
        r[..d].copy_from_slice(t.obs);
        r[d..d + a].copy_from_slice(t.action);
        r[d + a] = t.reward;
        r[d + a + 1..2 * d + a + 1].copy_from_slice(t.next_obs);
        r[2 * d + a + 1] = if t.terminated { 1.0 } else { 0.0 };
        self.head = (slot + 1) % self.capacity;
        slot
    }

    /// Stores validated rows from `head` on, evicting the oldest at capacity.
    pub(crate) fn push_rows(&mut self, rows: &Rows) {
        let (d, a, n) = (self.obs_dim, self.act_dim, rows.reward.len());
        if self.len < self.capacity {
            self.data
                .reserve(n.min(self.capacity - self.len) * self.stride());
        }
        for i in 0..n {
            self.push_unchecked(&Transition {
                obs: &rows.obs[i * d..(i + 1) * d],
                action: &rows.action[i * a..(i + 1) * a],
                reward: rows.reward[i],
                next_obs: &rows.next_obs[i * d..(i + 1) * d],
                terminated: rows.terminated[i] != 0,
            });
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
        let mut s = Self::new(capacity, obs_dim, act_dim)?;
        let terminated: Vec<u8> = cols.done.iter().map(|&x| (x != 0.0) as u8).collect();
        s.push_rows(&Rows {
            obs: &cols.obs,
            action: &cols.action,
            reward: &cols.reward,
            next_obs: &cols.next_obs,
            terminated: &terminated,
        });
        s.head = head;
        Ok(s)
    }
}
