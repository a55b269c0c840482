//! Everything that crosses an apex process boundary. Today: the spaces of an environment and the
//! run spec that the learner, actors and checkpoints agree on. Transport codecs and message
//! framing arrive with the distributed mode; they will live here too, never in a transport crate.

mod space;
mod spec;

pub use space::{BoxSpace, SpaceError};
pub use spec::RunSpec;
