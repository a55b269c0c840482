//! The learner: SAC and TD3 on OFENet features, as in Kei Ota's thesis (Part I).
//!
//! Read in this order: [`config`] (every hyper-parameter), [`features`] (OFENet's auxiliary
//! step), [`agent`] (networks, optimisers, the shared critic step), [`adam`], [`sac`] and [`td3`] (one
//! update each, top to bottom), [`srank`], [`checkpoint`] (on-disk format), [`trainer`] (the
//! single-process loop: the thesis' "w/o Ape-X" mode), [`apex`] (the learner process of the
//! distributed mode).

pub mod adam;
pub mod agent;
pub mod apex;
pub mod checkpoint;
pub mod config;
pub mod features;
pub mod metrics;
pub mod sac;
pub mod srank;
pub mod td3;
#[cfg(test)]
mod tests;
pub mod trainer;

pub use agent::{Agent, UpdateStats};
pub use config::{Algo, ConfigError, TrainConfig};
pub use trainer::{TrainError, TrainSummary, Trainer};
