use crate::BoxSpace;
use serde::{Deserialize, Serialize};

/// What every process of a run must agree on about the environment: written into the run
/// directory and each checkpoint, checked when weights or transitions are loaded.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunSpec {
    /// gymnasium id, e.g. `Pendulum-v1`.
    pub env_id: String,
    pub observation_space: BoxSpace,
    pub action_space: BoxSpace,
    /// Steps after which an episode is truncated (gymnasium's `TimeLimit`).
    pub max_episode_steps: usize,
}

impl RunSpec {
    pub fn obs_dim(&self) -> usize {
        self.observation_space.dim()
    }

    pub fn act_dim(&self) -> usize {
        self.action_space.dim()
    }

    /// FNV-1a of the spec's JSON: what [`crate::wire::Hello`] carries, so a process started
    /// for another env (or other bounds) is refused before it sends a transition.
    pub fn hash(&self) -> u64 {
        crate::fnv1a(serde_json::to_string(self).unwrap_or_default().as_bytes())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_through_json() {
        let spec = RunSpec {
            env_id: "Pendulum-v1".into(),
            observation_space: BoxSpace::uniform(3, -8.0, 8.0),
            action_space: BoxSpace::uniform(1, -2.0, 2.0),
            max_episode_steps: 200,
        };
        let text = serde_json::to_string(&spec).unwrap();
        let back: RunSpec = serde_json::from_str(&text).unwrap();
        assert_eq!(back, spec);
        assert_eq!((back.obs_dim(), back.act_dim()), (3, 1));
    }
}
