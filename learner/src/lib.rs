//! The learner: SAC and TD3 on OFENet features, as in Kei Ota's thesis (Part I), and the one
//! training loop that both modes of a run share.
//!
//! Read in this order: [`config`] (every hyper-parameter of the learner), [`features`]
//! (OFENet's auxiliary step), [`rl`] (what one RL update changes, the shared critic step),
//! [`agent`] (every network and optimiser, one update end to end),
//! [`adam`], [`sac`] and [`td3`] (one update each, top to bottom), [`srank`], [`checkpoint`]
//! (on-disk format), [`learner`] (the loop, fed by an [`Experience`] and feeding a
//! [`WeightSink`]), [`remote`] (the replay server and the weight broadcast of the distributed
//! mode). The single-process mode's experience lives with the run assembly (`apex-run`), which
//! owns the actors' collector too: this crate knows nothing of actors.

pub mod adam;
pub mod agent;
pub mod checkpoint;
pub mod config;
mod evaluator;
pub mod features;
pub mod learner;
pub mod metrics;
pub mod remote;
pub mod rl;
pub mod sac;
pub mod srank;
pub mod td3;
#[cfg(test)]
mod tests;

pub use agent::{Agent, UpdateStats};
pub use config::{ConfigError, LearnerConfig};
pub use learner::{End, Experience, Learner, Restarts, TrainError, TrainSummary, WeightSink};
