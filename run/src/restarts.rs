//! When a crashed process of a distributed run starts again, and when its crashes end the run.
//!
//! A role that exits `limit` times within [`WINDOW`] ends the run (the replay and the learner
//! at their 10th, an actor at its 100th): a process that cannot start fails the same way each
//! time, while a week-long run may lose a process now and then and go on. Each restart waits a
//! back-off of 0.2 s doubling to 5 s with the crashes in the window; the launcher keeps
//! watching the other processes and its stop flag meanwhile ([`Crashes::due`]).

use std::collections::VecDeque;
use std::time::{Duration, Instant};

/// The span over which a role's crashes count towards its limit.
pub const WINDOW: Duration = Duration::from_secs(3600);

/// The crashes of one role, and its restart to come.
#[derive(Debug)]
pub struct Crashes {
    limit: usize,
    /// When it exited, within the window.
    recent: VecDeque<Instant>,
    /// The restarts made in the run.
    pub total: u64,
    due: Option<Instant>,
}

impl Crashes {
    pub fn new(limit: usize) -> Self {
        Self {
            limit,
            recent: VecDeque::new(),
            total: 0,
            due: None,
        }
    }

    /// Counts an exit at `now`: `Err(n)` when it is the `limit`th within the window (`n`
    /// crashes), else the restart is due after the back-off it returns.
    pub fn exited(&mut self, now: Instant) -> Result<Duration, usize> {
        while self
            .recent
            .front()
            .is_some_and(|&t| now.duration_since(t) >= WINDOW)
        {
            self.recent.pop_front();
        }
        self.recent.push_back(now);
        let n = self.recent.len();
        if n >= self.limit {
            return Err(n);
        }
        let wait = backoff(n);
        self.due = Some(now + wait);
        Ok(wait)
    }

    /// Whether its restart is due at `now`: it is then counted, and no longer to come.
    pub fn due(&mut self, now: Instant) -> bool {
        let due = self.due.is_some_and(|t| now >= t);
        if due {
            self.due = None;
            self.total += 1;
        }
        due
    }
}

/// The wait before a restart after `n` crashes in the window: 0.2 s, doubling, at most 5 s, so
/// a crash loop neither spins nor leaves a run waiting long after one crash.
fn backoff(n: usize) -> Duration {
    Duration::from_millis(200 << n.saturating_sub(1).min(5)).min(Duration::from_secs(5))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_limit_counts_crashes_within_the_window_only() {
        let (t0, mut c) = (Instant::now(), Crashes::new(10));
        // Nine crashes a minute apart: restarted each time, later each time (to 5 s).
        let waits: Vec<_> = (0..9)
            .map(|i| c.exited(t0 + Duration::from_secs(60 * i)).unwrap())
            .collect();
        assert_eq!(waits[0], Duration::from_millis(200));
        assert_eq!(waits[8], Duration::from_secs(5));
        // The tenth within the hour ends the run.
        assert_eq!(c.exited(t0 + Duration::from_secs(600)), Err(10));
        // Nine crashes, then a quiet hour: the next is the first of a new window.
        let mut c = Crashes::new(10);
        for i in 0..9 {
            c.exited(t0 + Duration::from_secs(i)).unwrap();
        }
        let later = t0 + WINDOW + Duration::from_secs(10);
        assert_eq!(c.exited(later), Ok(Duration::from_millis(200)));
    }

    #[test]
    fn a_restart_is_due_once_its_back_off_has_passed_and_only_once() {
        let (t0, mut c) = (Instant::now(), Crashes::new(10));
        assert!(!c.due(t0));
        let wait = c.exited(t0).unwrap();
        assert!(!c.due(t0 + wait / 2));
        assert!(c.due(t0 + wait));
        assert!(!c.due(t0 + wait * 2));
        assert_eq!(c.total, 1, "restarts made, not crashes");
    }
}
