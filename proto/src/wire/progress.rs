use super::{Header, Kind, WireError, open, start};

/// Learner → whoever watches the run (the launcher's progress display): where the run
/// stands. Body: env_steps u64, grad_steps u64, last and best evaluation return f64 each
/// (NaN: none yet). Newest only; a watcher that misses one reads the next.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Progress {
    pub env_steps: u64,
    pub grad_steps: u64,
    pub last_eval_return: Option<f64>,
    pub best_eval_return: Option<f64>,
}

impl Progress {
    pub fn encode(&self, run: u64, buf: &mut Vec<u8>) {
        let header = Header {
            kind: Kind::Progress,
            run,
            sender: 0,
            seq: self.grad_steps,
        };
        let mut w = start(buf, &header);
        w.u64(self.env_steps);
        w.u64(self.grad_steps);
        w.f64(self.last_eval_return.unwrap_or(f64::NAN));
        w.f64(self.best_eval_return.unwrap_or(f64::NAN));
    }

    pub fn decode(bytes: &[u8], run: u64) -> Result<Self, WireError> {
        let (_, mut r) = open(bytes, Kind::Progress, run)?;
        let env_steps = r.u64("env_steps")?;
        let grad_steps = r.u64("grad_steps")?;
        let last = r.f64("last_eval_return")?;
        let best = r.f64("best_eval_return")?;
        r.finish()?;
        let some = |v: f64| (!v.is_nan()).then_some(v);
        Ok(Self {
            env_steps,
            grad_steps,
            last_eval_return: some(last),
            best_eval_return: some(best),
        })
    }
}

/// Replay → the learner (and whoever watches the run): where the replay stands. Sent when it
/// starts and then at most every [`ReplayStatus::EVERY`] while it takes transitions, every
/// second without. Body: incarnation u64 (a number drawn anew each time a replay process
/// starts: a change says the replay restarted, and what it was asked before is lost), inserted
/// u64 (transitions it has taken over the run, its restarts included: the run's env steps),
/// size u64 (transitions it holds). Newest only.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ReplayStatus {
    pub incarnation: u64,
    pub inserted: u64,
    pub size: u64,
}

impl ReplayStatus {
    /// Shortest interval between two statuses.
    pub const EVERY: std::time::Duration = std::time::Duration::from_millis(20);

    pub fn encode(&self, run: u64, buf: &mut Vec<u8>) {
        let header = Header {
            kind: Kind::ReplayStatus,
            run,
            sender: 0,
            seq: self.inserted,
        };
        let mut w = start(buf, &header);
        w.u64(self.incarnation);
        w.u64(self.inserted);
        w.u64(self.size);
    }

    pub fn decode(bytes: &[u8], run: u64) -> Result<Self, WireError> {
        let (_, mut r) = open(bytes, Kind::ReplayStatus, run)?;
        let incarnation = r.u64("incarnation")?;
        let inserted = r.u64("inserted")?;
        let size = r.u64("size")?;
        r.finish()?;
        if size > inserted {
            return Err(WireError::Insane {
                field: "size",
                value: size,
            });
        }
        Ok(Self {
            incarnation,
            inserted,
            size,
        })
    }
}
