//! Deterministic evaluation: the thesis' "average return" of a policy, over a fixed set of
//! episode seeds so every evaluation of a run sees the same starts.

use crate::{Env, EnvError, VecEnv};

/// Returns of evaluation episodes.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalResult {
    pub mean: f64,
    pub std: f64,
    pub returns: Vec<f64>,
}

/// Runs `episodes` episodes, one env per episode stepped as a batch, env `k` seeded with
/// `seed + k`. `act` maps a batch of observations to actions in `[-1, 1]` (the networks'
/// space; the greedy policy `tanh(μ)` in apex), which are rescaled to the env's bounds.
pub fn evaluate(
    mut act: impl FnMut(&[f32]) -> Vec<f32>,
    make: impl FnMut() -> Result<Box<dyn Env>, EnvError>,
    episodes: usize,
    seed: u64,
) -> Result<EvalResult, EnvError> {
    let mut envs = VecEnv::new(episodes, seed, make)?;
    let space = envs.spec().action_space.clone();
    let d = space.dim();
    let mut returns: Vec<Option<f64>> = vec![None; envs.len()];
    let mut env_actions = vec![0.0; envs.len() * d];
    while returns.iter().any(Option::is_none) {
        let actions = act(envs.obs());
        for (u, x) in actions.chunks_exact(d).zip(env_actions.chunks_exact_mut(d)) {
            space.from_unit(u, x);
        }
        for &(i, ret, _) in &envs.step(&env_actions)?.finished {
            returns[i].get_or_insert(ret);
        }
    }
    Ok(EvalResult::of(returns.into_iter().flatten().collect()))
}

impl EvalResult {
    /// The mean and (population) standard deviation of `returns`, one or more.
    pub fn of(returns: Vec<f64>) -> Self {
        let n = returns.len() as f64;
        let mean = returns.iter().sum::<f64>() / n;
        let std = (returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / n).sqrt();
        Self { mean, std, returns }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_episode_is_counted_once_and_seeds_fix_the_result() {
        let make = || crate::make("Pendulum-v1");
        let zero = |obs: &[f32]| vec![0.0; obs.len() / 3];
        let a = evaluate(zero, make, 4, 7).unwrap();
        assert_eq!(a.returns.len(), 4);
        assert_eq!(evaluate(zero, make, 4, 7).unwrap(), a);
        assert_ne!(evaluate(zero, make, 4, 8).unwrap().returns, a.returns);
        let mean = a.returns.iter().sum::<f64>() / 4.0;
        assert!((a.mean - mean).abs() < 1e-9 && a.std >= 0.0);
    }
}
