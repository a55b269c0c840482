//! The single-process mode, the thesis' "w/o Ape-X" (Algorithm 1): the learner's loop fed by
//! an in-process collector and uniform replay ([`LocalExperience`]), its policy handed straight
//! to that collector ([`LocalPolicy`]). Collection is metered by the updates: one env step of
//! every env pays for `updates_per_step` updates each, after `random_steps` uniform random
//! ones; OFENet pre-training batches pay for nothing.

use crate::TrainConfig;
use crate::run_dir::{self, RunError};
use apex_actor::Collector;
use apex_envs::{VecEnv, make};
use apex_learner::checkpoint::{self, TrainState};
use apex_learner::{Agent, Experience, Learner, TrainError, TrainSummary, WeightSink};
use apex_nets::Policy;
use apex_proto::wire::{EvalOrder, Progress};
use apex_proto::{Batch, Draw};
use apex_replay::ReplayBuffer;
use apex_telemetry::Metrics;
use rand::SeedableRng;
use rand::rngs::StdRng;
use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex};

/// The newest policy, from the learner to the collector (the in-process broadcast).
#[derive(Clone, Default)]
pub struct LocalPolicy(Arc<Mutex<Option<Policy>>>);

impl LocalPolicy {
    fn take(&self) -> Option<Policy> {
        self.0.lock().ok().and_then(|mut p| p.take())
    }
}

impl WeightSink for LocalPolicy {
    fn publish(&mut self, agent: &Agent, _: Option<EvalOrder>) -> Result<(), TrainError> {
        if let Ok(mut slot) = self.0.lock() {
            *slot = Some(agent.policy());
        }
        Ok(())
    }
}

pub struct LocalExperience {
    collector: Collector,
    replay: ReplayBuffer,
    rng: StdRng,
    batch: Batch,
    batch_size: usize,
    newest: LocalPolicy,
    /// The policy the collector acts with.
    acting: Option<Policy>,
    random_steps: u64,
    /// Collection ends here: the run's `total_steps`.
    total_steps: u64,
    updates_per_step: usize,
    /// Updates the collected steps have paid for and no batch has been drawn for yet.
    owed: usize,
    env_steps: u64,
    returns: Vec<f64>,
}

impl LocalExperience {
    fn collect(&mut self) -> Result<(), TrainError> {
        if let Some(p) = self.newest.take() {
            self.acting = Some(p);
        }
        let warm_up = self.env_steps < self.random_steps;
        if warm_up && self.env_steps == 0 {
            tracing::info!(
                random_steps = self.random_steps,
                "acting at random until the warm-up is collected"
            );
        }
        let policy = if warm_up { None } else { self.acting.as_ref() };
        // Built-in envs: every row is a transition.
        let got = self.collector.step(policy)?;
        let n = got.transitions.len();
        self.replay.insert_batch(&got.transitions)?;
        self.returns
            .extend(got.finished.iter().map(|&(_, ret, _)| ret));
        self.env_steps += n as u64;
        if self.env_steps >= self.random_steps {
            self.owed += self.updates_per_step * n;
        }
        Ok(())
    }
}

impl Experience for LocalExperience {
    /// `false` also when the run's steps are all collected and paid for (a run shorter than
    /// its warm-up only ever collects).
    fn next_batch(&mut self, draw: Draw, stop: &AtomicBool) -> Result<bool, TrainError> {
        while self.env_steps < self.random_steps || self.replay.is_empty() {
            if stop.load(std::sync::atomic::Ordering::Relaxed) || self.env_steps >= self.total_steps
            {
                return Ok(false);
            }
            self.collect()?;
        }
        if draw == Draw::Update {
            while self.owed == 0 {
                if self.env_steps >= self.total_steps {
                    return Ok(false);
                }
                self.collect()?;
            }
            self.owed -= 1;
        }
        self.replay
            .sample(self.batch_size, &mut self.rng, &mut self.batch)?;
        Ok(true)
    }

    fn batch(&self) -> &Batch {
        &self.batch
    }

    fn weights(&self) -> Option<&[f32]> {
        None
    }

    fn priorities(&mut self, _: u64, _: Vec<f32>) -> Result<(), TrainError> {
        Ok(())
    }

    fn env_steps(&self) -> u64 {
        self.env_steps
    }

    fn finished_returns(&mut self) -> Vec<f64> {
        std::mem::take(&mut self.returns)
    }

    fn replay(&self) -> Option<&ReplayBuffer> {
        Some(&self.replay)
    }
}

/// A single-process run, assembled and ready to [`SingleRun::run`].
pub struct SingleRun {
    learner: Learner,
    experience: LocalExperience,
    policy: LocalPolicy,
}

impl SingleRun {
    /// A fresh run of `cfg` in `run_dir` (created; must not hold a checkpoint already).
    pub fn new(mut cfg: TrainConfig, run_dir: &Path) -> Result<Self, RunError> {
        // Its env is built in this process, so its spec is known here.
        let spec = run_dir::create(&mut cfg, run_dir)?.ok_or(RunError::NoSpec)?;
        let agent = Agent::new(
            &cfg.learner,
            spec.obs_dim(),
            spec.act_dim(),
            apex_nets::device(cfg.learner.device).map_err(TrainError::from)?,
        );
        let replay = ReplayBuffer::new(cfg.replay_capacity, spec.obs_dim(), spec.act_dim())
            .map_err(TrainError::from)?;
        Ok(Self::assemble(
            cfg,
            run_dir,
            agent,
            replay,
            TrainState::default(),
        )?)
    }

    /// Continues the single-process run in `run_dir` from its checkpoint, replay included.
    pub fn resume(cfg: TrainConfig, run_dir: &Path) -> Result<Self, RunError> {
        let (_, restored) = checkpoint::restore_newest(run_dir)
            .map_err(TrainError::from)?
            .ok_or_else(|| TrainError::NoCheckpoint(run_dir.display().to_string()))?;
        let replay = restored.replay.ok_or_else(|| {
            TrainError::NoCheckpoint(format!(
                "{} (its checkpoint holds no replay: not a single-process run)",
                run_dir.display()
            ))
        })?;
        Ok(Self::assemble(
            cfg,
            run_dir,
            restored.agent,
            replay,
            restored.state,
        )?)
    }

    fn assemble(
        cfg: TrainConfig,
        run_dir: &Path,
        agent: Agent,
        replay: ReplayBuffer,
        state: TrainState,
    ) -> Result<Self, TrainError> {
        // Envs restart from fresh episodes; a resumed run seeds them past the steps it has done.
        let seed = cfg.learner.seed.wrapping_add(state.env_steps);
        let envs = VecEnv::new(cfg.num_envs, seed, || make(&cfg.learner.env_id))?;
        let experience = LocalExperience {
            collector: Collector::new(Box::new(envs), cfg.exploration(), seed ^ 0xac70),
            rng: StdRng::seed_from_u64(seed ^ 0x4e91a7),
            batch: Batch::default(),
            batch_size: cfg.learner.batch_size,
            newest: LocalPolicy::default(),
            acting: None,
            random_steps: cfg.random_steps as u64,
            total_steps: cfg.learner.total_steps as u64,
            updates_per_step: cfg.updates_per_step,
            owed: 0,
            env_steps: state.env_steps,
            returns: Vec::new(),
            replay,
        };
        let policy = experience.newest.clone();
        let mut learner_cfg = cfg.learner.clone();
        // The collector acts with the policy of every env step's last update.
        learner_cfg.publish_weights_every = cfg.updates_per_step * cfg.num_envs;
        let learner = Learner::new(learner_cfg, run_dir, agent, state, &Metrics::new())?;
        Ok(Self {
            learner,
            experience,
            policy,
        })
    }

    /// Calls `f` after every update and evaluation (a progress bar).
    pub fn on_status(mut self, f: impl FnMut(&Progress) + 'static) -> Self {
        self.learner = self.learner.on_status(f);
        self
    }

    /// Trains to `total_steps` or until `stop` (then evaluated and checkpointed, as a finished
    /// run; `--resume` continues it).
    pub fn run(&mut self, stop: &AtomicBool) -> Result<TrainSummary, TrainError> {
        self.learner
            .run(&mut self.experience, &mut self.policy, stop)
    }
}
