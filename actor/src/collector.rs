use apex_envs::{BatchEnv, EnvError};
use apex_nets::Policy;
use apex_proto::Transitions;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

/// How actions are perturbed while collecting.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Exploration {
    /// Sample the SAC policy `tanh(μ + σ ε)`.
    Sample,
    /// TD3: `clip(tanh(μ) + N(0, σ²), -1, 1)`.
    Gaussian { sigma: f32 },
}

/// Steps a [`BatchEnv`] with a policy. Actions are produced in `[-1, 1]` (the networks' space,
/// which the replay stores) and rescaled to the env's bounds only to step it.
pub struct Collector {
    envs: Box<dyn BatchEnv>,
    exploration: Exploration,
    rng: StdRng,
    obs: Vec<f32>,
    /// Unit-space actions of the last step, `n × act_dim`.
    actions: Vec<f32>,
    env_actions: Vec<f32>,
    eps: Vec<f32>,
}

impl Collector {
    pub fn new(envs: Box<dyn BatchEnv>, exploration: Exploration, seed: u64) -> Self {
        let width = envs.len() * envs.spec().act_dim();
        let obs = envs.obs().to_vec();
        Self {
            envs,
            exploration,
            rng: StdRng::seed_from_u64(seed),
            obs,
            actions: vec![0.0; width],
            env_actions: vec![0.0; width],
            eps: vec![0.0; width],
        }
    }

    pub fn envs(&self) -> &dyn BatchEnv {
        &*self.envs
    }

    /// The observations the next step acts on.
    pub fn obs(&self) -> &[f32] {
        self.envs.obs()
    }

    /// Return, length and env index of the episodes that ended on the last step.
    pub fn finished(&self) -> &[(usize, f64, usize)] {
        &self.envs.last().finished
    }

    /// One step of every env: uniform random actions without a policy (warm-up), else the
    /// policy with this collector's exploration. Row `i` is env `i`'s transition, read in
    /// place from the envs' buffers; actions are in `[-1, 1]`. The envs listed beside them
    /// made no transition this step (their rows are to be left out).
    pub fn step(
        &mut self,
        policy: Option<&Policy>,
    ) -> Result<(Transitions<'_>, &[usize]), EnvError> {
        match policy {
            None => {
                for a in &mut self.actions {
                    *a = self.rng.random_range(-1.0..=1.0);
                }
            }
            Some(policy) => {
                for e in &mut self.eps {
                    *e = StandardNormal.sample(&mut self.rng);
                }
                self.actions = match self.exploration {
                    Exploration::Sample => policy.act(self.envs.obs(), Some(&self.eps)),
                    Exploration::Gaussian { sigma } => {
                        let mut a = policy.act(self.envs.obs(), None);
                        for x in &mut a {
                            let e: f32 = StandardNormal.sample(&mut self.rng);
                            *x = (*x + sigma * e).clamp(-1.0, 1.0);
                        }
                        a
                    }
                };
            }
        }
        let space = &self.envs.spec().action_space;
        let d = space.dim();
        for (u, x) in self
            .actions
            .chunks_exact(d)
            .zip(self.env_actions.chunks_exact_mut(d))
        {
            space.from_unit(u, x);
        }
        self.obs.copy_from_slice(self.envs.obs());
        let step = self.envs.step(&self.env_actions)?;
        let t = Transitions {
            obs: &self.obs,
            action: &self.actions,
            reward: &step.reward,
            next_obs: &step.next_obs,
            terminated: &step.terminated,
            truncated: &step.truncated,
        };
        Ok((t, &step.failed))
    }
}

/// Returns and lengths of evaluation episodes, in the order they ended.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Evaluation {
    pub returns: Vec<f64>,
    pub lengths: Vec<usize>,
}

impl Collector {
    /// Starts evaluation episodes: every env anew, env `i` seeded with `seed + i`.
    pub fn begin_evaluation(&mut self, seed: u64) -> Result<(), EnvError> {
        self.envs.reset(Some(seed))
    }

    /// One step of every env with the greedy policy (`tanh(μ)`, the thesis' evaluation); the
    /// episodes that ended join `done` (an episode whose env failed does not count).
    pub fn evaluation_step(
        &mut self,
        policy: &Policy,
        done: &mut Evaluation,
    ) -> Result<(), EnvError> {
        let space = &self.envs.spec().action_space;
        let d = space.dim();
        let actions = policy.act(self.envs.obs(), None);
        for (u, x) in actions
            .chunks_exact(d)
            .zip(self.env_actions.chunks_exact_mut(d))
        {
            space.from_unit(u, x);
        }
        for &(_, ret, len) in &self.envs.step(&self.env_actions)?.finished {
            done.returns.push(ret);
            done.lengths.push(len);
        }
        Ok(())
    }

    /// Ends evaluation episodes: every env starts anew for collection.
    pub fn end_evaluation(&mut self) -> Result<(), EnvError> {
        self.envs.reset(None)
    }
}
