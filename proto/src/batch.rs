//! The two columnar layouts of transitions. Collected ones ([`Transitions`], [`TransitionBuf`])
//! travel from envs to the replay; the minibatch ([`Batch`]) is what the replay samples into,
//! the wire carries it ([`crate::wire::SampleReply`]), the learner uploads it.

/// `n` sampled transitions, columnar and row-major: `obs` is `n × obs_dim`, and so on.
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

/// A prioritized minibatch: the transitions, their replay keys and importance weights.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PrioritizedBatch {
    pub batch: Batch,
    pub keys: Vec<u64>,
    pub weights: Vec<f32>,
    /// The β the weights were computed with.
    pub beta: f64,
}

/// `n` collected transitions as borrowed columns, row-major (`obs` is `n × obs_dim`, …): the one
/// view of experience on its way in. The collector yields it from its envs' buffers, an actor
/// appends it to a [`TransitionBuf`] and sends that, the wire decoder reads it in place out of a
/// message ([`crate::wire::TransitionView::rows`]), and the replays store from it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Transitions<'a> {
    pub obs: &'a [f32],
    pub action: &'a [f32],
    pub reward: &'a [f32],
    pub next_obs: &'a [f32],
    /// 1 where the episode terminated (no bootstrap from `next_obs`), else 0.
    pub terminated: &'a [u8],
    /// 1 where a time limit cut the episode, else 0.
    pub truncated: &'a [u8],
}

impl<'a> Transitions<'a> {
    pub fn len(&self) -> usize {
        self.reward.len()
    }

    pub fn is_empty(&self) -> bool {
        self.reward.is_empty()
    }

    /// The first column whose length disagrees with `len()` rows of these dims, as
    /// `(field, expected, got)`.
    pub fn mismatch(&self, obs_dim: usize, act_dim: usize) -> Option<(&'static str, usize, usize)> {
        let n = self.len();
        [
            ("obs", n * obs_dim, self.obs.len()),
            ("action", n * act_dim, self.action.len()),
            ("next_obs", n * obs_dim, self.next_obs.len()),
            ("terminated", n, self.terminated.len()),
            ("truncated", n, self.truncated.len()),
        ]
        .into_iter()
        .find(|(_, expected, got)| expected != got)
    }

    /// Rows `from..to`.
    pub fn slice(&self, from: usize, to: usize, obs_dim: usize, act_dim: usize) -> Self {
        Self {
            obs: &self.obs[from * obs_dim..to * obs_dim],
            action: &self.action[from * act_dim..to * act_dim],
            reward: &self.reward[from..to],
            next_obs: &self.next_obs[from * obs_dim..to * obs_dim],
            terminated: &self.terminated[from..to],
            truncated: &self.truncated[from..to],
        }
    }
}

/// Owned columns of [`Transitions`] that rows are appended to: an actor's batch not yet sent.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TransitionBuf {
    obs: Vec<f32>,
    action: Vec<f32>,
    reward: Vec<f32>,
    next_obs: Vec<f32>,
    terminated: Vec<u8>,
    truncated: Vec<u8>,
}

impl TransitionBuf {
    /// A buffer of these columns, as they are (check them with [`Transitions::mismatch`]).
    pub fn from_columns(
        obs: Vec<f32>,
        action: Vec<f32>,
        reward: Vec<f32>,
        next_obs: Vec<f32>,
        terminated: Vec<u8>,
        truncated: Vec<u8>,
    ) -> Self {
        Self {
            obs,
            action,
            reward,
            next_obs,
            terminated,
            truncated,
        }
    }

    pub fn len(&self) -> usize {
        self.reward.len()
    }

    pub fn is_empty(&self) -> bool {
        self.reward.is_empty()
    }

    pub fn rows(&self) -> Transitions<'_> {
        Transitions {
            obs: &self.obs,
            action: &self.action,
            reward: &self.reward,
            next_obs: &self.next_obs,
            terminated: &self.terminated,
            truncated: &self.truncated,
        }
    }

    pub fn extend(&mut self, t: &Transitions) {
        self.obs.extend_from_slice(t.obs);
        self.action.extend_from_slice(t.action);
        self.reward.extend_from_slice(t.reward);
        self.next_obs.extend_from_slice(t.next_obs);
        self.terminated.extend_from_slice(t.terminated);
        self.truncated.extend_from_slice(t.truncated);
    }

    /// Empties the buffer, keeping its allocations.
    pub fn clear(&mut self) {
        self.obs.clear();
        self.action.clear();
        self.reward.clear();
        self.next_obs.clear();
        self.terminated.clear();
        self.truncated.clear();
    }
}
