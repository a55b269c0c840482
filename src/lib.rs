//! The `apex` command's library side: the benchmarks (`apex bench`) and the learning curves
//! (`apex plot`).

pub mod bench;
pub mod plot;
