//! The acting side of a run: N environments stepped together with one batched policy forward per
//! step ([`Collector`]) and the exploration of each algorithm ([`Exploration`]). The
//! single-process mode (`apex-run`) drives a `Collector` from the learner's loop; the
//! `apex-actor` process of the distributed mode ([`process`]) drives the same one, and keeps
//! its batches until the replay acknowledges them ([`outbox`]). On a remote host, one
//! [`relay`] can download the weights for all of its actors.

mod collector;
pub mod ext_env;
pub mod outbox;
mod patience;
pub mod process;
pub mod relay;

pub use collector::{Collected, Collector, Evaluation, Exploration};
pub use outbox::SpoolFull;
pub use process::{ActorError, ActorProcess, ActorSummary, ActorsConfig};
