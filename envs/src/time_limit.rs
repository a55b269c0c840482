use crate::{Env, EnvError, Outcome, RewardTerm};
use apex_proto::RunSpec;

/// gymnasium's `TimeLimit`: `truncated` becomes true on the `max_episode_steps`-th step.
pub struct TimeLimit<E> {
    inner: E,
    elapsed: usize,
}

impl<E: Env> TimeLimit<E> {
    pub fn new(inner: E) -> Self {
        Self { inner, elapsed: 0 }
    }

    pub fn elapsed(&self) -> usize {
        self.elapsed
    }

    /// Starts an episode through the wrapped env's own reset (e.g. `MujocoEnv::reset_to` a
    /// recorded state).
    pub fn reset_with<R>(&mut self, reset: impl FnOnce(&mut E) -> R) -> R {
        self.elapsed = 0;
        reset(&mut self.inner)
    }
}

impl<E: Env> Env for TimeLimit<E> {
    fn spec(&self) -> &RunSpec {
        self.inner.spec()
    }

    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]) -> Result<(), EnvError> {
        self.elapsed = 0;
        self.inner.reset(seed, obs)
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<Outcome, EnvError> {
        let mut out = self.inner.step(action, obs)?;
        self.elapsed += 1;
        if self.elapsed >= self.inner.spec().max_episode_steps {
            out.truncated = true;
        }
        Ok(out)
    }

    fn reward_terms(&self) -> &[RewardTerm] {
        self.inner.reward_terms()
    }

    fn aux_target_dims(&self) -> Option<Vec<usize>> {
        self.inner.aux_target_dims()
    }
}
