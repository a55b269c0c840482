//! The `apex` command's library side: its command line, the benchmarks (`apex bench`) and the
//! learning curves (`apex plot`).

pub mod bench;
pub mod cli;
pub mod plot;
