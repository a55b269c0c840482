//! Experience replay. The uniform FIFO buffer here serves the single-process trainer; the
//! prioritized replay server of the distributed mode will live beside it.

mod snapshot;
mod uniform;

pub use uniform::{Batch, ReplayBuffer, ReplayError};
