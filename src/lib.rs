//! The `apex` command's library side: what the binary runs besides training (benchmarks).

pub mod bench;
