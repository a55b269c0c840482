use apex_envs::{BatchEnv, EnvError, VecStep};
use apex_nets::Policy;
use apex_proto::Transitions;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};
use std::ops::Range;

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
///
/// Envs another process steps in halves ([`HalfSteps`]) are kept busy: each [`Collector::step`]
/// starts the step of the half that waits (its actions from its newest observations), then
/// ends the other's and returns its transitions, so one half's step is under way between
/// calls. [`Collector::settle`] ends it before evaluating.
pub struct Collector {
    envs: Box<dyn BatchEnv>,
    acts: Actions,
    /// The rows of the returned envs that made no transition, counted from the first returned.
    failed: Vec<usize>,
    /// In halves: the half whose step ends next.
    due: usize,
}

/// The actions of each env's step under way (or last), and what they acted on.
struct Actions {
    exploration: Exploration,
    rng: StdRng,
    /// The observations they act on, `n × obs_dim`.
    obs: Vec<f32>,
    /// In the networks' space, `n × act_dim`.
    unit: Vec<f32>,
    /// In the env's bounds.
    env: Vec<f32>,
    eps: Vec<f32>,
}

/// The transitions of the envs whose step just ended: row `i` is the `i`-th of them, read in
/// place from the envs' buffers. The envs in `failed` (rows) made no transition; `finished`
/// are the episodes that ended (return, length, env index).
pub struct Collected<'a> {
    pub transitions: Transitions<'a>,
    pub failed: &'a [usize],
    pub finished: &'a [(usize, f64, usize)],
}

impl Collector {
    pub fn new(envs: Box<dyn BatchEnv>, exploration: Exploration, seed: u64) -> Self {
        let width = envs.len() * envs.spec().act_dim();
        let acts = Actions {
            exploration,
            rng: StdRng::seed_from_u64(seed),
            obs: envs.obs().to_vec(),
            unit: vec![0.0; width],
            env: vec![0.0; width],
            eps: vec![0.0; width],
        };
        Self {
            envs,
            acts,
            failed: Vec::new(),
            due: 0,
        }
    }

    pub fn envs(&self) -> &dyn BatchEnv {
        &*self.envs
    }

    /// The observations the next step acts on.
    pub fn obs(&self) -> &[f32] {
        self.envs.obs()
    }

    /// One step of every env, or (in halves) of the half whose step was under way; actions
    /// are in `[-1, 1]`.
    pub fn step(&mut self, policy: Option<&Policy>) -> Result<Collected<'_>, EnvError> {
        let a = self.envs.spec().act_dim();
        if self.envs.halves().is_none() {
            let all = 0..self.envs.len();
            self.acts.choose(policy, &*self.envs, all.clone());
            let step = self.envs.step(&self.acts.env)?;
            return Ok(collected(&self.acts, &mut self.failed, step, all));
        }
        let Some(halves) = self.envs.halves() else {
            unreachable!("looked at above")
        };
        let (due, other) = (self.due, 1 - self.due);
        for h in [due, other] {
            if !halves.under_way(h) {
                let rows = halves.half(h);
                self.acts.choose(policy, &*halves, rows.clone());
                halves.begin(h, &self.acts.env[rows.start * a..rows.end * a])?;
            }
        }
        self.due = other;
        let rows = halves.half(due);
        let step = halves.end(due)?;
        Ok(collected(&self.acts, &mut self.failed, step, rows))
    }

    /// Ends the step under way of a half, if any (before an evaluation resets the envs):
    /// its transitions.
    pub fn settle(&mut self) -> Result<Option<Collected<'_>>, EnvError> {
        let due = self.due;
        let Some(halves) = self.envs.halves().filter(|h| h.under_way(due)) else {
            return Ok(None);
        };
        self.due = 1 - due;
        let rows = halves.half(due);
        let step = halves.end(due)?;
        Ok(Some(collected(&self.acts, &mut self.failed, step, rows)))
    }
}

impl Actions {
    /// Chooses the actions of `envs`' rows `rows` from their newest observations: uniform
    /// random without a policy (warm-up), else the policy with this collector's exploration.
    fn choose<E: BatchEnv + ?Sized>(
        &mut self,
        policy: Option<&Policy>,
        envs: &E,
        rows: Range<usize>,
    ) {
        let (d, a) = (envs.spec().obs_dim(), envs.spec().act_dim());
        let (obs, cells) = (rows.start * d..rows.end * d, rows.start * a..rows.end * a);
        self.obs[obs.clone()].copy_from_slice(&envs.obs()[obs.clone()]);
        let unit = &mut self.unit[cells.clone()];
        match policy {
            None => {
                for x in unit.iter_mut() {
                    *x = self.rng.random_range(-1.0..=1.0);
                }
            }
            Some(policy) => {
                let eps = &mut self.eps[cells.clone()];
                for e in eps.iter_mut() {
                    *e = StandardNormal.sample(&mut self.rng);
                }
                let o = &self.obs[obs];
                match self.exploration {
                    Exploration::Sample => unit.copy_from_slice(&policy.act(o, Some(eps))),
                    Exploration::Gaussian { sigma } => {
                        for (x, m) in unit.iter_mut().zip(policy.act(o, None)) {
                            let e: f32 = StandardNormal.sample(&mut self.rng);
                            *x = (m + sigma * e).clamp(-1.0, 1.0);
                        }
                    }
                }
            }
        }
        let space = &envs.spec().action_space;
        for (u, x) in self.unit[cells.clone()]
            .chunks_exact(a)
            .zip(self.env[cells].chunks_exact_mut(a))
        {
            space.from_unit(u, x);
        }
    }
}

/// The transitions of the envs `rows` of a step.
fn collected<'a>(
    acts: &'a Actions,
    failed: &'a mut Vec<usize>,
    step: &'a VecStep,
    rows: Range<usize>,
) -> Collected<'a> {
    let (obs, actions, n) = (&acts.obs, &acts.unit, step.reward.len());
    let (d, a) = (obs.len() / n, actions.len() / n);
    failed.clear();
    failed.extend(step.failed.iter().map(|i| i - rows.start));
    Collected {
        transitions: Transitions {
            obs: &obs[rows.start * d..rows.end * d],
            action: &actions[rows.start * a..rows.end * a],
            reward: &step.reward[rows.clone()],
            next_obs: &step.next_obs[rows.start * d..rows.end * d],
            terminated: &step.terminated[rows.clone()],
            truncated: &step.truncated[rows],
        },
        failed,
        finished: &step.finished,
    }
}

/// Returns and lengths of evaluation episodes, in the order they ended.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Evaluation {
    pub returns: Vec<f64>,
    pub lengths: Vec<usize>,
}

impl Collector {
    /// Starts evaluation episodes: every env anew, env `i` seeded with `seed + i` (after
    /// [`Collector::settle`]).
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
            .zip(self.acts.env.chunks_exact_mut(d))
        {
            space.from_unit(u, x);
        }
        for &(_, ret, len) in &self.envs.step(&self.acts.env)?.finished {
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
