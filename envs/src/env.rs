use apex_proto::{RunSpec, SpaceError};
use rand::SeedableRng;
use rand::rngs::StdRng;

/// What a step returns besides the observation, which it writes in place.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Outcome {
    pub reward: f64,
    /// The MDP reached a terminal state: do not bootstrap from the next observation.
    pub terminated: bool,
    /// The episode was cut (time limit): the next observation is still a valid bootstrap.
    pub truncated: bool,
}

/// One term of the last step's reward, as gymnasium's `info["reward_*"]` entries.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RewardTerm {
    pub name: &'static str,
    pub value: f64,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum EnvError {
    #[error("bad action for {env}: {source}")]
    BadAction {
        env: String,
        #[source]
        source: SpaceError,
    },
    #[error("observation buffer for {env} has length {got}, expected {expected}")]
    BadObsBuffer {
        env: String,
        expected: usize,
        got: usize,
    },
    #[error("step called on {0} before reset")]
    NotReset(String),
    #[error("bad state for {env}: {reason}")]
    BadState { env: String, reason: String },
    /// A registered env this build or machine cannot run (MuJoCo without its library).
    #[error("{id} is not available here: {reason}")]
    Unavailable { id: String, reason: String },
    #[error("unknown environment id `{id}`; available: {available}")]
    UnknownId { id: String, available: String },
    /// An env served by another process that cannot go on as it is (its protocol, a server
    /// that came back serving another env): the actor must not go on with it.
    #[error("env server {env}: {reason}")]
    Served { env: String, reason: String },
    /// A stop came while waiting for an env (a server that is gone, a reset that takes long).
    #[error("stopped while waiting for {0}")]
    Stopped(String),
}

/// One environment with gymnasium's `reset`/`step` semantics.
pub trait Env: Send {
    /// Id, spaces and time limit. The time limit is applied by [`crate::TimeLimit`].
    fn spec(&self) -> &RunSpec;

    /// Starts an episode. `Some(seed)` reseeds the env's generator, as gymnasium's
    /// `reset(seed=...)`; `None` continues the current stream.
    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]) -> Result<(), EnvError>;

    /// Applies `action` and writes the next observation into `obs`.
    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<Outcome, EnvError>;

    /// The terms the last step's reward is the sum of (forward, control, contact, survive…),
    /// for logging; empty for envs whose reward is one term.
    fn reward_terms(&self) -> &[RewardTerm] {
        &[]
    }

    /// The observation dims OFENet's auxiliary task should predict by default; `None` = all.
    /// Envs leave out what is not a function of state and action (contact forces).
    fn aux_target_dims(&self) -> Option<Vec<usize>> {
        None
    }
}

/// The start of every reset: a right-sized observation buffer, and `Some(seed)` reseeds the
/// env's generator (`None` continues its stream).
pub(crate) fn start_reset(
    spec: &RunSpec,
    rng: &mut StdRng,
    seed: Option<u64>,
    obs: &[f32],
) -> Result<(), EnvError> {
    check_obs(spec, obs)?;
    if seed.is_some() {
        *rng = rng_from(seed);
    }
    Ok(())
}

/// `Some(seed)`: a reproducible stream, as NumPy's `default_rng(seed)` in gymnasium's reset.
pub(crate) fn rng_from(seed: Option<u64>) -> StdRng {
    match seed {
        Some(s) => StdRng::seed_from_u64(s),
        None => StdRng::from_os_rng(),
    }
}

/// The checks every env runs on its arguments before touching its state.
pub(crate) fn check_step(spec: &RunSpec, action: &[f32], obs: &[f32]) -> Result<(), EnvError> {
    spec.action_space
        .validate(action)
        .map_err(|source| EnvError::BadAction {
            env: spec.env_id.clone(),
            source,
        })?;
    check_obs(spec, obs)
}

pub(crate) fn check_obs(spec: &RunSpec, obs: &[f32]) -> Result<(), EnvError> {
    if obs.len() != spec.obs_dim() {
        return Err(EnvError::BadObsBuffer {
            env: spec.env_id.clone(),
            expected: spec.obs_dim(),
            got: obs.len(),
        });
    }
    Ok(())
}
