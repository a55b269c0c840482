//! The `apex` command's library side: benchmarks, and the launcher of the distributed mode.

pub mod bench;
pub mod launch;
