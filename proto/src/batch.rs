//! The minibatch, the one columnar layout of sampled transitions: the replay samples into it,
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
