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
