//! Environments with gymnasium's semantics, behind one [`Env`] trait.
//!
//! - [`Env`]: reset with a seed, step to `(reward, terminated, truncated)` writing the observation
//!   into the caller's buffer (no allocation per step).
//! - [`TimeLimit`]: gymnasium's `TimeLimit` wrapper; [`make`] applies it from the registry.
//! - [`VecEnv`]: N envs stepped together with auto-reset, the layout actors batch inference on;
//!   [`BatchEnv`] is what an actor steps, a `VecEnv` or envs another process serves.
//! - [`registry`]: gymnasium ids to constructors, and the catalogue `apex envs` prints.
//! - [`evaluate`]: the deterministic evaluation episodes of a policy.
//! - classic control (plain equations), [`rapier`]: pure-Rust tasks (a planar runner, the
//!   thesis' placement task), and, with the `mujoco` feature, [`mujoco`]: the locomotion tasks
//!   of the paper on real MuJoCo.

mod classic;
mod env;
mod evaluate;
#[cfg(feature = "mujoco")]
pub mod mujoco;
pub mod rapier;
pub mod registry;
mod time_limit;
mod vec_env;

pub use apex_proto::{BoxSpace, RunSpec};
pub use classic::{MountainCarContinuous, Pendulum};
pub use env::{Env, EnvError, Outcome, RewardTerm};
pub use evaluate::{EvalResult, evaluate};
pub use registry::make;
pub use time_limit::TimeLimit;
pub use vec_env::{BatchEnv, EnvFaults, HalfSteps, VecEnv, VecStep};
