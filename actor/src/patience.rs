//! Waiting for what another process must do first (a run to start, a free env server): a
//! back-off that doubles up to a most, a stop looked at every 50 ms, and a line every 10 s
//! saying what is awaited, so a waiting actor neither spins nor falls silent.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

const SAY_EVERY: Duration = Duration::from_secs(10);

pub(crate) struct Patience {
    pause: Duration,
    most: Duration,
    said: Option<Instant>,
}

impl Patience {
    /// Pauses of `first`, doubling to `most`.
    pub(crate) fn new(first: Duration, most: Duration) -> Self {
        Self {
            pause: first,
            most,
            said: None,
        }
    }

    /// Calls `say` (the first time, then at most every 10 s) and waits the next pause;
    /// `false`: `stop` was raised.
    pub(crate) fn wait(&mut self, stop: &AtomicBool, say: impl FnOnce()) -> bool {
        if self.said.is_none_or(|t| t.elapsed() >= SAY_EVERY) {
            say();
            self.said = Some(Instant::now());
        }
        pause(stop, self.pause);
        self.pause = (self.pause * 2).min(self.most);
        !stop.load(Ordering::Relaxed)
    }
}

/// Sleeps `d`, or until `stop` is raised.
pub(crate) fn pause(stop: &AtomicBool, d: Duration) {
    let until = Instant::now() + d;
    while Instant::now() < until && !stop.load(Ordering::Relaxed) {
        std::thread::sleep(Duration::from_millis(50).min(until - Instant::now()));
    }
}
