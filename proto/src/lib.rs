//! Everything that crosses an apex process boundary: the spaces of an environment, the run
//! spec that every process and checkpoint agrees on, the wire format of the messages between
//! processes ([`wire`]), the names of the services that carry them ([`services`]), the run
//! directory every process reads ([`run_dir`]), the versioned tensor files that on-disk
//! state is written in, and the env protocol between an actor and an env served from another
//! process ([`env_protocol`]). No transport code lives here.

mod atomic;
mod batch;
pub mod env_protocol;
pub mod run_dir;
pub mod services;
mod space;
mod spec;
pub mod tensor_file;
mod vocab;
pub mod wire;

pub use atomic::{fsync, write_atomic, write_atomic_with};
pub use batch::{Batch, PrioritizedBatch, TransitionBuf, Transitions};
pub use run_dir::{RunDir, RunDirError};
pub use services::{RunId, Service};
pub use space::{BoxSpace, SpaceError};
pub use spec::{RunSpec, SpecError};
pub use tensor_file::FileError;
pub use vocab::{Algo, Draw, Mode, fnv1a};
