//! The acting side of a run: N environments stepped together with one batched policy forward per
//! step ([`Collector`]), the exploration of each algorithm ([`Exploration`]), and deterministic
//! evaluation ([`evaluate`]). The single-process trainer drives a `Collector` in its own loop;
//! the `apex-actor` process of the distributed mode ([`process`]) drives the same one.

mod collector;
mod evaluate;
pub mod process;

pub use collector::{Collector, Exploration, Transitions};
pub use evaluate::{EvalResult, evaluate};
pub use process::{ActorProcess, ActorsConfig};
