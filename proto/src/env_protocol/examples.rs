//! Canonical messages of a server of two Pendulum envs, for the codec's tests on both sides:
//! this crate's, and the drift check between the Rust and the Python codec
//! (`tests/tests/env_bridge.rs`, `tests/python/protocol_drift.py`).

use super::{Dims, EnvFailure, ServedSpec, Status, Stepped, VERSION};
use crate::BoxSpace;

/// The sizes of [`spec`]'s answers.
pub const DIMS: Dims = Dims {
    envs: 2,
    obs: 3,
    act: 1,
    terms: 1,
};

/// Infinite bounds, a reward term, OFENet's dims and a description that is not ASCII.
pub fn spec() -> ServedSpec {
    ServedSpec {
        protocol: VERSION,
        description: "Pendulum-v1 (gymnasium), ü".into(),
        num_envs: 2,
        observation_space: BoxSpace {
            low: vec![-1.0, -1.0, f32::NEG_INFINITY],
            high: vec![1.0, 1.0, f32::INFINITY],
        },
        action_space: BoxSpace::uniform(1, -2.0, 2.0),
        max_episode_steps: 200,
        reward_terms: vec!["cost".into()],
        aux_target_dims: Some(vec![0, 2]),
        partial_steps: true,
        pid: 4242,
    }
}

/// A step of both envs: env 0 failed, env 1 stopped for safety.
pub fn stepped() -> Stepped {
    Stepped {
        first: 0,
        obs: vec![0.5, -0.25, 3.0, 1.0, 0.0, -7.5],
        next_obs: vec![0.5, -0.25, 3.0, 0.125, 0.75, 8.0],
        reward: vec![-1.5, -0.0625],
        terms: vec![1.5, 0.0625],
        terminated: vec![0, 0],
        truncated: vec![0, 1],
        status: vec![Status::Failed, Status::SafetyStop],
        failures: vec![EnvFailure {
            env: 0,
            step: 37,
            message: "RuntimeError: the gripper jammed".into(),
        }],
    }
}

/// A step of the second env only, which failed: its failure names it among all the envs.
pub fn stepped_part() -> Stepped {
    Stepped {
        first: 1,
        obs: vec![1.0, 0.0, -7.5],
        next_obs: vec![0.125, 0.75, 8.0],
        reward: vec![-0.0625],
        terms: vec![0.0625],
        terminated: vec![0],
        truncated: vec![0],
        status: vec![Status::Failed],
        failures: vec![EnvFailure {
            env: 1,
            step: 3,
            message: "ValueError: NaN".into(),
        }],
    }
}
