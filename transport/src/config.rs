use serde::{Deserialize, Serialize};

/// Limits of the shared-memory services of a run. Every process of the run must use the same
/// values: iceoryx2 refuses to open a service with limits other than those it was created with.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TransportConfig {
    /// Most actor processes that may publish transitions at once (restarts included: a dead
    /// actor's port is reclaimed when its node is cleaned up).
    pub max_actors: usize,
    /// Transition batches the replay's queue holds per actor before the actor waits for it.
    pub transition_queue: usize,
    /// Sampled minibatches that may be in flight to the learner (its prefetch depth).
    pub sample_queue: usize,
    /// Priority updates the replay's queue holds before the learner waits for it.
    pub priority_queue: usize,
}

impl Default for TransportConfig {
    fn default() -> Self {
        Self {
            max_actors: 16,
            transition_queue: 64,
            sample_queue: 8,
            priority_queue: 64,
        }
    }
}
