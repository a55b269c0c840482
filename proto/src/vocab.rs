//! Words every role of a run uses the same way: which algorithm trains (the learner builds its
//! networks from it, an actor picks its exploration from it) and how the run is laid out over
//! processes (the launcher starts it, `--resume` continues it the same way).

use serde::{Deserialize, Serialize};

/// The RL algorithm of a run.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Algo {
    /// SAC (Haarnoja et al. 2018) with a learned temperature; actors sample the policy.
    #[default]
    Sac,
    /// TD3 (Fujimoto et al. 2018); actors add Gaussian noise (Ape-X's ladder of scales).
    Td3,
}

impl Algo {
    pub fn name(self) -> &'static str {
        match self {
            Self::Sac => "sac",
            Self::Td3 => "td3",
        }
    }
}

/// How a run is laid out over processes, recorded in its `config.toml` (`mode`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    /// Ape-X: a replay server, a learner and actor processes (the default of `apex train`).
    #[default]
    Apex,
    /// The thesis' "w/o Ape-X" mode: collection and updates in one process (`--no-apex`).
    Single,
}

/// What a minibatch is for, said by the learner in each sample request: the replay's rate
/// limiter counts only [`Draw::Update`] batches against the replay ratio, and the first one
/// tells it that the warm-up is over (the learner has just published its first policy).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Draw {
    /// OFENet pre-training on the warm-up data (thesis: 10k auxiliary updates before RL).
    Pretrain,
    /// One OFENet + RL update.
    Update,
}

/// FNV-1a, 64 bit: the one cheap, stable hash of the protocol (run ids, specs, networks).
pub fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fnv1a_matches_the_reference_vectors() {
        assert_eq!(fnv1a(b""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(fnv1a(b"a"), 0xaf63_dc4c_8601_ec8c);
        assert_eq!(fnv1a(b"foobar"), 0x8594_4171_f739_67e8);
    }
}
