//! The `apex` command's library side: the benchmarks (`apex bench`).

pub mod bench;
