use crate::{Env, EnvError};
use apex_proto::RunSpec;
use std::ops::Range;

/// The result of stepping every env once; rows are envs, row-major.
#[derive(Clone, Debug, Default)]
pub struct VecStep {
    /// The observation each transition ends in: the true final observation where an episode
    /// ended, which is what the replay must store.
    pub next_obs: Vec<f32>,
    pub reward: Vec<f32>,
    /// 1 where the episode terminated, else 0 (bytes, as [`apex_proto::Transitions`] has them).
    pub terminated: Vec<u8>,
    /// 1 where a time limit ended the episode, else 0.
    pub truncated: Vec<u8>,
    /// Return and length of the episodes that ended on this step, with the env index.
    pub finished: Vec<(usize, f64, usize)>,
    /// Envs whose step made no transition (an env served by another process that failed, or
    /// whose server was lost): their rows are to be left out; their episodes are over.
    pub failed: Vec<usize>,
}

impl VecStep {
    /// The step of `n` envs of `obs_dim` before their first: zeros.
    pub fn zeros(n: usize, obs_dim: usize) -> Self {
        Self {
            next_obs: vec![0.0; n * obs_dim],
            reward: vec![0.0; n],
            terminated: vec![0; n],
            truncated: vec![0; n],
            finished: Vec::new(),
            failed: Vec::new(),
        }
    }
}

/// N envs stepped together, as an actor batches them: the built-in [`VecEnv`], or the envs
/// another process serves (`apex_actor::ext_env`).
pub trait BatchEnv {
    fn len(&self) -> usize;

    fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn spec(&self) -> &RunSpec;

    /// The observations to act on, `len() × obs_dim`.
    fn obs(&self) -> &[f32];

    /// Steps env `i` with row `i` of `actions` (`len() × act_dim`, in the env's bounds).
    fn step(&mut self, actions: &[f32]) -> Result<&VecStep, EnvError>;

    /// What the last step returned (zeros before the first).
    fn last(&self) -> &VecStep;

    /// Starts a new episode in every env, env `i` seeded with `seed + i` (`None`: each goes on
    /// with its own generator): the fixed starts of evaluation episodes.
    fn reset(&mut self, seed: Option<u64>) -> Result<(), EnvError>;

    /// What went wrong so far (envs of this process never fail on their own).
    fn faults(&self) -> EnvFaults {
        EnvFaults::default()
    }

    /// `hook` is called about every 250 ms while a step or reset waits for envs another
    /// process steps (a robot's long reset): the actor keeps its link alive meanwhile. Envs of
    /// this process never wait.
    fn while_waiting(&mut self, hook: Box<dyn FnMut()>) {
        drop(hook);
    }

    /// These envs stepped in two halves ([`HalfSteps`]), when another process steps them and
    /// can step a part of them; `None`: one step of all of them at a time.
    fn halves(&mut self) -> Option<&mut dyn HalfSteps> {
        None
    }
}

/// Envs another process steps, stepped in two halves: one half's step is under way while the
/// actor computes the other half's actions, so the server steps all the time and the actor's
/// inference and the round trip hide behind its stepping. [`BatchEnv::step`] and
/// [`BatchEnv::reset`] are for when no half's step is under way.
pub trait HalfSteps: BatchEnv {
    /// The envs (rows) of half `h`, 0 or 1.
    fn half(&self, h: usize) -> Range<usize>;

    /// Whether half `h`'s step is under way.
    fn under_way(&self, h: usize) -> bool;

    /// Starts the step of half `h`'s envs with `actions`, its rows (in the env's bounds).
    fn begin(&mut self, h: usize, actions: &[f32]) -> Result<(), EnvError>;

    /// Waits for half `h`'s step: [`BatchEnv::last`] then holds its rows (the other half's
    /// are as they were), and its `finished` and `failed` name that half's envs only.
    fn end(&mut self, h: usize) -> Result<&VecStep, EnvError>;
}

/// The faults of envs another process serves, as an actor's summary counts them.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct EnvFaults {
    /// Steps that failed (raised, NaN, a wrong shape): no transition, the episode ended.
    pub env_failures: u64,
    /// Episodes the env ended for safety.
    pub safety_stops: u64,
    /// Times the env's server went away and another took its place.
    pub servers_lost: u64,
}

/// N copies of one env stepped together. An env whose episode ends is reset in the same step
/// (gymnasium's "same-step" autoreset): [`VecEnv::obs`] then holds the first observation of the
/// new episode, while [`VecStep::next_obs`] keeps the final one.
pub struct VecEnv {
    envs: Vec<Box<dyn Env>>,
    spec: RunSpec,
    obs: Vec<f32>,
    step: VecStep,
    returns: Vec<f64>,
    lengths: Vec<usize>,
}

impl VecEnv {
    /// Builds `n` envs from `make` and resets env `i` with `seed + i`.
    pub fn new(
        n: usize,
        seed: u64,
        mut make: impl FnMut() -> Result<Box<dyn Env>, EnvError>,
    ) -> Result<Self, EnvError> {
        let envs = (0..n.max(1))
            .map(|_| make())
            .collect::<Result<Vec<_>, _>>()?;
        let spec = envs[0].spec().clone();
        let (n, d) = (envs.len(), spec.obs_dim());
        let mut v = Self {
            envs,
            obs: vec![0.0; n * d],
            step: VecStep::zeros(n, d),
            returns: vec![0.0; n],
            lengths: vec![0; n],
            spec,
        };
        v.reset_all(Some(seed))?;
        Ok(v)
    }

    /// Starts a new episode in every env, env `i` seeded with `seed + i`.
    pub fn reset_all(&mut self, seed: Option<u64>) -> Result<(), EnvError> {
        let d = self.spec.obs_dim();
        for (i, env) in self.envs.iter_mut().enumerate() {
            let seed = seed.map(|s| s.wrapping_add(i as u64));
            env.reset(seed, &mut self.obs[i * d..(i + 1) * d])?;
            self.returns[i] = 0.0;
            self.lengths[i] = 0;
        }
        Ok(())
    }

    pub fn len(&self) -> usize {
        self.envs.len()
    }

    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    pub fn spec(&self) -> &RunSpec {
        &self.spec
    }

    /// What the last [`VecEnv::step`] returned (zeros before the first).
    pub fn last(&self) -> &VecStep {
        &self.step
    }

    /// The observations to act on, `len() × obs_dim`.
    pub fn obs(&self) -> &[f32] {
        &self.obs
    }

    /// Steps env `i` with row `i` of `actions` (`len() × act_dim`). All actions are checked
    /// before any env moves, so a bad batch leaves every env where it was.
    pub fn step(&mut self, actions: &[f32]) -> Result<&VecStep, EnvError> {
        let (d, a) = (self.spec.obs_dim(), self.spec.act_dim());
        let expected = self.len() * a;
        if actions.len() != expected {
            return Err(EnvError::BadAction {
                env: self.spec.env_id.clone(),
                source: apex_proto::SpaceError::WrongLength {
                    expected,
                    got: actions.len(),
                },
            });
        }
        for row in actions.chunks_exact(a) {
            self.spec
                .action_space
                .validate(row)
                .map_err(|source| EnvError::BadAction {
                    env: self.spec.env_id.clone(),
                    source,
                })?;
        }
        self.step.finished.clear();
        for (i, env) in self.envs.iter_mut().enumerate() {
            let next = &mut self.step.next_obs[i * d..(i + 1) * d];
            let out = env.step(&actions[i * a..(i + 1) * a], next)?;
            self.step.reward[i] = out.reward as f32;
            self.step.terminated[i] = out.terminated as u8;
            self.step.truncated[i] = out.truncated as u8;
            self.returns[i] += out.reward;
            self.lengths[i] += 1;
            let obs = &mut self.obs[i * d..(i + 1) * d];
            if out.terminated || out.truncated {
                self.step
                    .finished
                    .push((i, self.returns[i], self.lengths[i]));
                self.returns[i] = 0.0;
                self.lengths[i] = 0;
                env.reset(None, obs)?;
            } else {
                obs.copy_from_slice(next);
            }
        }
        Ok(&self.step)
    }
}

impl BatchEnv for VecEnv {
    fn len(&self) -> usize {
        VecEnv::len(self)
    }

    fn spec(&self) -> &RunSpec {
        VecEnv::spec(self)
    }

    fn obs(&self) -> &[f32] {
        VecEnv::obs(self)
    }

    fn step(&mut self, actions: &[f32]) -> Result<&VecStep, EnvError> {
        VecEnv::step(self, actions)
    }

    fn last(&self) -> &VecStep {
        VecEnv::last(self)
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<(), EnvError> {
        self.reset_all(seed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::make;

    #[test]
    fn auto_resets_and_keeps_the_final_observation() {
        let mut v = VecEnv::new(3, 7, || make("Pendulum-v1")).unwrap();
        assert_eq!(v.obs().len(), 9);
        let mut finished = 0;
        for t in 1..=200 {
            let step = v.step(&[0.5, -0.5, 0.0]).unwrap().clone();
            assert!(step.truncated.iter().all(|&x| x == (t == 200) as u8));
            finished += step.finished.len();
            if t == 200 {
                // The stored final observation differs from the fresh reset one.
                assert_ne!(&step.next_obs[0..3], &v.obs()[0..3]);
            }
        }
        assert_eq!(finished, 3);
        assert!(v.step(&[0.0; 3]).unwrap().finished.is_empty());
    }

    #[test]
    fn same_seed_same_trajectory_and_distinct_envs() {
        let run = || {
            let mut v = VecEnv::new(2, 11, || make("Pendulum-v1")).unwrap();
            (0..50)
                .map(|_| v.step(&[1.0, 1.0]).unwrap().next_obs.clone())
                .collect::<Vec<_>>()
        };
        let a = run();
        assert_eq!(a, run());
        assert_ne!(a[0][0..3], a[0][3..6], "envs must get different seeds");
    }

    #[test]
    fn bad_batches_are_rejected_before_any_env_moves() {
        let mut v = VecEnv::new(2, 0, || make("Pendulum-v1")).unwrap();
        let before = v.obs().to_vec();
        assert!(v.step(&[0.0]).is_err());
        assert!(v.step(&[0.0, f32::NAN]).is_err());
        assert_eq!(v.obs(), &before[..]);
        assert!(VecEnv::new(2, 0, || make("Nope-v0")).is_err());
    }
}
