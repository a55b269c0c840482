use apex_envs::{EnvError, VecEnv};
use apex_nets::Policy;
use serde::Serialize;

/// Returns of deterministic evaluation episodes.
#[derive(Clone, Debug, Serialize)]
pub struct EvalResult {
    pub mean: f64,
    pub std: f64,
    pub returns: Vec<f64>,
}

/// Runs `episodes` episodes of the greedy policy `tanh(μ)`, one env per episode stepped as a
/// batch, env `k` seeded with `seed + k`.
pub fn evaluate(
    policy: &Policy,
    make: impl FnMut() -> Result<Box<dyn apex_envs::Env>, EnvError>,
    episodes: usize,
    seed: u64,
) -> Result<EvalResult, EnvError> {
    let mut envs = VecEnv::new(episodes, seed, make)?;
    let space = envs.spec().action_space.clone();
    let d = space.dim();
    let mut returns: Vec<Option<f64>> = vec![None; envs.len()];
    let mut env_actions = vec![0.0; envs.len() * d];
    while returns.iter().any(Option::is_none) {
        let actions = policy.act(envs.obs(), None);
        for (u, x) in actions.chunks_exact(d).zip(env_actions.chunks_exact_mut(d)) {
            space.from_unit(u, x);
        }
        for &(i, ret, _) in &envs.step(&env_actions)?.finished {
            returns[i].get_or_insert(ret);
        }
    }
    let returns: Vec<f64> = returns.into_iter().flatten().collect();
    let n = returns.len() as f64;
    let mean = returns.iter().sum::<f64>() / n;
    let std = (returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / n).sqrt();
    Ok(EvalResult { mean, std, returns })
}
