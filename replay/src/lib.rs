//! Experience replay: the uniform FIFO buffer of the single-process mode, the prioritized
//! replay with its rate limiter and its MCAP segments on disk ([`segments`]), and (feature
//! `server`, on by default) the `apex-replay` server built on them ([`server`]). Without the
//! feature this is a plain library: no shared memory, no process code.

mod error;
#[cfg(feature = "server")]
mod identity;
#[cfg(feature = "server")]
pub mod join;
#[cfg(feature = "server")]
mod links;
pub mod memory;
mod prioritized;
mod rate_limiter;
pub mod segments;
#[cfg(feature = "server")]
pub mod server;
mod snapshot;
mod storage;
mod tree;
mod uniform;

pub use error::ReplayError;
pub use prioritized::{
    PrioritizedBatch, PrioritizedConfig, PrioritizedReplay, PriorityState, UpdateOutcome,
};
pub use rate_limiter::{RateLimiter, RateLimiterConfig};
pub use storage::{Batch, Transitions};
pub use uniform::ReplayBuffer;

/// Starts loading the cache line at the start of `x`; only a hint. Sampling reads scattered
/// tree nodes and records: issuing every load of a pass before using any overlaps their misses.
#[inline(always)]
fn prefetch<T>(x: &[T]) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: SSE is in the x86_64 baseline; a prefetch never faults and changes no memory.
    unsafe {
        use std::arch::x86_64::{_MM_HINT_T0, _mm_prefetch};
        _mm_prefetch::<_MM_HINT_T0>(x.as_ptr().cast());
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = x;
}
