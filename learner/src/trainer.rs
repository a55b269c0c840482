//! The single-process trainer, the thesis' "w/o Ape-X" mode (Algorithm 1): random-action warm-up,
//! OFENet pre-training on that data, then one OFENet + one RL update per env step, with
//! deterministic evaluation every `eval_every` steps.
//!
//! A run directory holds `config.toml` (resolved config), `spec.json` (the env's spaces),
//! `metrics.jsonl` (one [`Record`] per evaluation) and `checkpoint/` (see [`checkpoint`]).

use crate::agent::{Agent, UpdateStats};
use crate::checkpoint::{self, CheckpointError, Probe, TrainState};
use crate::config::{ConfigError, TrainConfig};
use crate::metrics::{MetricsWriter, Record};
use apex_actor::{Collector, evaluate};
use apex_envs::{EnvError, VecEnv, make};
use apex_nets::{DeviceError, Policy, device};
use apex_replay::{Batch, ReplayBuffer, ReplayError};
use indicatif::{ProgressBar, ProgressStyle};
use rand::SeedableRng;
use rand::rngs::StdRng;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Env(#[from] EnvError),
    #[error(transparent)]
    Replay(#[from] ReplayError),
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    #[error(transparent)]
    Device(#[from] DeviceError),
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{0} has no checkpoint to resume from")]
    NoCheckpoint(String),
    #[error(transparent)]
    Transport(#[from] apex_transport::TransportError),
    #[error(transparent)]
    Wire(#[from] apex_proto::wire::WireError),
    #[error("weights: {0}")]
    Weights(String),
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> TrainError + '_ {
    move |source| TrainError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// What a finished run reports.
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct TrainSummary {
    pub run_dir: PathBuf,
    pub env_steps: u64,
    pub grad_steps: u64,
    pub best_eval_return: Option<f64>,
    pub last_eval_return: Option<f64>,
    pub wall_s: f64,
}

const PROBE_ROWS: usize = 8;

pub struct Trainer {
    cfg: TrainConfig,
    run_dir: PathBuf,
    agent: Agent,
    replay: ReplayBuffer,
    collector: Collector,
    state: TrainState,
    metrics: MetricsWriter,
    policy: Option<Policy>,
    rng: StdRng,
    batch: Batch,
    progress: ProgressBar,
    started: Instant,
    last_eval_return: Option<f64>,
    last_stats: Option<UpdateStats>,
    finished_returns: Vec<f64>,
    /// Set by Ctrl-C (see [`Trainer::stop_on`]): the run ends early, evaluated and saved.
    stop: Option<Arc<AtomicBool>>,
}

impl Trainer {
    /// A fresh run in `run_dir` (created; must not hold a checkpoint already).
    pub fn new(mut cfg: TrainConfig, run_dir: &Path) -> Result<Self, TrainError> {
        cfg.validate()?;
        let env = make(&cfg.env_id)?;
        cfg.apply_env_defaults(&*env);
        let spec = env.spec().clone();
        if let Some(&d) = cfg
            .ofenet
            .target_dims
            .iter()
            .find(|&&d| d >= spec.obs_dim())
        {
            return Err(ConfigError::Invalid {
                key: "ofenet.target_dims",
                reason: format!(
                    "dimension {d} is outside the {}-dim observation",
                    spec.obs_dim()
                ),
            }
            .into());
        }
        std::fs::create_dir_all(run_dir).map_err(io(run_dir))?;
        if run_dir.join("checkpoint").exists() {
            return Err(TrainError::Io {
                path: run_dir.display().to_string(),
                source: std::io::Error::new(
                    std::io::ErrorKind::AlreadyExists,
                    "holds a checkpoint already; use --resume or another --run-dir",
                ),
            });
        }
        let cfg_path = run_dir.join("config.toml");
        std::fs::write(&cfg_path, cfg.to_toml()).map_err(io(&cfg_path))?;
        let spec_path = run_dir.join("spec.json");
        let spec_json = serde_json::to_string_pretty(&spec).unwrap_or_default();
        std::fs::write(&spec_path, spec_json).map_err(io(&spec_path))?;
        let agent = Agent::new(&cfg, spec.obs_dim(), spec.act_dim(), device(cfg.device)?);
        let replay = ReplayBuffer::new(cfg.replay_capacity, spec.obs_dim(), spec.act_dim())?;
        Self::assemble(cfg, run_dir, agent, replay, TrainState::default())
    }

    /// Continues the run in `run_dir` from its checkpoint; `total_steps` extends it.
    pub fn resume(run_dir: &Path, total_steps: Option<usize>) -> Result<Self, TrainError> {
        let dir = checkpoint::find(run_dir)
            .ok_or_else(|| TrainError::NoCheckpoint(run_dir.display().to_string()))?;
        let restored = checkpoint::restore(&dir)?;
        let mut cfg = restored.cfg.clone();
        if let Some(steps) = total_steps {
            cfg.total_steps = steps;
        }
        cfg.validate()?;
        let mut t = Self::assemble(
            cfg,
            run_dir,
            restored.agent,
            restored.replay,
            restored.state,
        )?;
        t.policy = (t.state.env_steps >= t.cfg.random_steps as u64).then(|| t.agent.policy());
        Ok(t)
    }

    fn assemble(
        cfg: TrainConfig,
        run_dir: &Path,
        agent: Agent,
        replay: ReplayBuffer,
        state: TrainState,
    ) -> Result<Self, TrainError> {
        // Envs restart from fresh episodes; a resumed run seeds them past the steps it has done.
        let seed = cfg.seed.wrapping_add(state.env_steps);
        let envs = VecEnv::new(cfg.num_envs, seed, || make(&cfg.env_id))?;
        let metrics_path = run_dir.join("metrics.jsonl");
        Ok(Self {
            collector: Collector::new(envs, cfg.exploration(), seed ^ 0xac70),
            metrics: MetricsWriter::append(&metrics_path).map_err(io(&metrics_path))?,
            rng: StdRng::seed_from_u64(seed ^ 0x4e91a7),
            run_dir: run_dir.to_path_buf(),
            progress: ProgressBar::hidden(),
            started: Instant::now(),
            policy: None,
            batch: Batch::default(),
            last_eval_return: None,
            last_stats: None,
            finished_returns: Vec::new(),
            stop: None,
            agent,
            replay,
            state,
            cfg,
        })
    }

    /// Draws a progress bar on stderr (when it is a terminal).
    pub fn with_progress(mut self) -> Self {
        let bar = ProgressBar::new(self.cfg.total_steps as u64);
        let style = ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} steps, ETA {eta} {msg}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar());
        bar.set_style(style);
        bar.set_position(self.state.env_steps);
        self.progress = bar;
        self
    }

    /// Ends the run early once `flag` is set (by SIGINT/SIGTERM): after the current env step it
    /// evaluates, checkpoints and returns the summary, as a finished run does; `--resume`
    /// continues it.
    pub fn stop_on(mut self, flag: Arc<AtomicBool>) -> Self {
        self.stop = Some(flag);
        self
    }

    fn stopping(&self) -> bool {
        self.stop
            .as_ref()
            .is_some_and(|f| f.load(Ordering::Relaxed))
    }

    pub fn run_dir(&self) -> &Path {
        &self.run_dir
    }

    pub fn agent(&self) -> &Agent {
        &self.agent
    }

    /// Runs to `total_steps`, evaluating, logging and checkpointing on the way.
    pub fn run(&mut self) -> Result<TrainSummary, TrainError> {
        let total = self.cfg.total_steps as u64;
        let every = self.cfg.eval_every as u64;
        let mut next_eval = (self.state.env_steps / every + 1) * every;
        let mut next_ckpt = match self.cfg.checkpoint_every as u64 {
            0 => u64::MAX,
            c => (self.state.env_steps / c + 1) * c,
        };
        self.progress.suspend(|| {
            tracing::info!(
                run_dir = %self.run_dir.display(),
                env = %self.cfg.env_id,
                algo = ?self.cfg.algo,
                ofenet = self.cfg.use_ofenet,
                from_step = self.state.env_steps,
                total,
                "training"
            )
        });
        while self.state.env_steps < total {
            self.step()?;
            self.progress.set_position(self.state.env_steps);
            let stopping = self.stopping();
            if stopping || self.state.env_steps >= next_eval || self.state.env_steps >= total {
                self.evaluate()?;
                next_eval = (self.state.env_steps / every + 1) * every;
            }
            if stopping {
                let env_steps = self.state.env_steps;
                self.progress
                    .suspend(|| tracing::info!(env_steps, "stopped: evaluated, checkpointing"));
                break;
            }
            if self.state.env_steps >= next_ckpt {
                self.checkpoint()?;
                next_ckpt += self.cfg.checkpoint_every as u64;
            }
        }
        self.checkpoint()?;
        self.progress.finish_and_clear();
        Ok(TrainSummary {
            run_dir: self.run_dir.clone(),
            env_steps: self.state.env_steps,
            grad_steps: self.agent.grad_steps,
            best_eval_return: self.state.best_eval_return,
            last_eval_return: self.last_eval_return,
            wall_s: self.wall_s(),
        })
    }

    fn wall_s(&self) -> f64 {
        self.state.wall_s + self.started.elapsed().as_secs_f64()
    }

    /// One env step of every env, then the updates it pays for.
    fn step(&mut self) -> Result<(), TrainError> {
        let acting = self.state.env_steps >= self.cfg.random_steps as u64;
        let (d, a) = (self.agent.obs_dim, self.agent.act_dim);
        let t = self
            .collector
            .step(if acting { self.policy.as_ref() } else { None })?;
        for i in 0..t.step.reward.len() {
            self.replay.push(
                &t.obs[i * d..(i + 1) * d],
                &t.actions[i * a..(i + 1) * a],
                t.step.reward[i],
                &t.step.next_obs[i * d..(i + 1) * d],
                t.step.terminated[i],
            )?;
        }
        for &(_, ret, _) in &t.step.finished {
            self.finished_returns.push(ret);
        }
        self.state.episodes += t.step.finished.len() as u64;
        let n = t.step.reward.len();
        self.state.env_steps += n as u64;
        if self.state.env_steps < self.cfg.random_steps as u64 || self.replay.is_empty() {
            return Ok(());
        }
        if !self.state.ofenet_pretrained {
            self.pretrain_ofenet()?;
        }
        // Dropped before the updates so Adam finds the actor's weights unshared.
        self.policy = None;
        for _ in 0..self.cfg.updates_per_step * n {
            self.replay
                .sample(self.cfg.batch_size, &mut self.rng, &mut self.batch)?;
            self.last_stats = Some(self.agent.update(&self.batch));
        }
        self.policy = Some(self.agent.policy());
        Ok(())
    }

    /// OFENet pre-training on the warm-up data (thesis: 10k updates before RL starts).
    fn pretrain_ofenet(&mut self) -> Result<(), TrainError> {
        if self.agent.uses_ofenet() {
            let mut last = None;
            for _ in 0..self.cfg.ofenet_pretrain_steps {
                self.replay
                    .sample(self.cfg.batch_size, &mut self.rng, &mut self.batch)?;
                last = self.agent.aux_update(&self.batch);
            }
            let steps = self.cfg.ofenet_pretrain_steps;
            self.progress
                .suspend(|| tracing::info!(steps, aux_loss = ?last, "OFENet pre-trained"));
        }
        self.state.ofenet_pretrained = true;
        Ok(())
    }

    fn evaluate(&mut self) -> Result<(), TrainError> {
        let policy = self.agent.policy();
        let id = self.cfg.env_id.clone();
        let result = evaluate(
            &policy,
            || make(&id),
            self.cfg.eval_episodes,
            self.cfg.eval_seed(),
        )?;
        self.replay
            .sample(self.cfg.batch_size, &mut self.rng, &mut self.batch)?;
        let srank = self.agent.srank(&self.batch);
        let wall_s = self.wall_s();
        let train_return = (!self.finished_returns.is_empty()).then(|| {
            self.finished_returns.iter().sum::<f64>() / self.finished_returns.len() as f64
        });
        self.finished_returns.clear();
        let record = Record {
            train_return,
            episodes: self.state.episodes,
            ..Record::new(
                self.state.env_steps,
                self.agent.grad_steps,
                self.agent.aux_steps,
                wall_s,
                &result,
                srank,
                self.last_stats.as_ref(),
            )
        };
        let path = self.run_dir.join("metrics.jsonl");
        self.metrics.write(&record).map_err(io(&path))?;
        self.last_eval_return = Some(result.mean);
        let best = self
            .state
            .best_eval_return
            .map_or(result.mean, |b| b.max(result.mean));
        self.state.best_eval_return = Some(best);
        self.progress.set_message(format!(
            "{:.0} steps/s, return {:.1} (best {best:.1}), srank {srank}",
            record.env_steps_per_s, result.mean
        ));
        self.progress.suspend(|| {
            tracing::info!(
                env_steps = record.env_steps,
                grad_steps = record.grad_steps,
                eval_return = format!("{:.1} ± {:.1}", result.mean, result.std),
                srank,
                steps_per_s = format!("{:.0}", record.env_steps_per_s),
                "evaluation"
            )
        });
        Ok(())
    }

    /// Writes `checkpoint/` with a probe of the current policy.
    pub fn checkpoint(&mut self) -> Result<(), TrainError> {
        let rows = self.replay.len().min(PROBE_ROWS);
        let obs = self.replay.first_observations(rows);
        let actions = self.agent.policy().act(&obs, None);
        self.state.grad_steps = self.agent.grad_steps;
        self.state.aux_steps = self.agent.aux_steps;
        let mut state = self.state.clone();
        state.wall_s = self.wall_s();
        state.probe = Probe { obs, actions };
        checkpoint::save(
            &self.run_dir.join("checkpoint"),
            &self.agent,
            &self.replay,
            &state,
        )?;
        Ok(())
    }
}
