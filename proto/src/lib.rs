//! Everything that crosses an apex process boundary. Today: the spaces of an environment, the
//! run spec that the learner, actors and checkpoints agree on, and the versioned tensor files
//! that on-disk state is written in. Transport codecs and message
//! framing arrive with the distributed mode; they will live here too, never in a transport crate.

mod space;
mod spec;
pub mod tensor_file;

pub use space::{BoxSpace, SpaceError};
pub use spec::RunSpec;
pub use tensor_file::FileError;
