#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ReplayError {
    #[error("{field} has length {got}, expected {expected}")]
    WrongLength {
        field: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("{field} holds a non-finite value at {index}; the transition was not stored")]
    NotFinite { field: &'static str, index: usize },
    #[error("priority {value} at {index} is not a finite non-negative number")]
    BadPriority { index: usize, value: f32 },
    #[error("cannot sample {want} transitions from a buffer holding {len}")]
    TooFew { want: usize, len: usize },
    #[error(
        "a replay of capacity {capacity} needs {} MiB when full ({record} bytes a transition, and the index), more than the {} MiB of memory available: lower the capacity",
        need >> 20,
        available >> 20
    )]
    TooLarge {
        capacity: usize,
        record: u64,
        need: u64,
        available: u64,
    },
    #[error("capacity must be positive")]
    ZeroCapacity,
    #[error("replay config: {key} {reason}")]
    BadConfig { key: &'static str, reason: String },
}
