//! The one training loop of both modes, as Acme's learner consumes a dataset: minibatches come
//! from an [`Experience`] (the in-process replay of the single-process mode, or the replay
//! server of the distributed mode: [`crate::remote`]), and the updated policy goes to a
//! [`WeightSink`] (the in-process collector, or the broadcast to the actor processes). Which
//! is which is decided where the run is assembled, not here.
//!
//! The loop (thesis Algorithm 1, and its Ape-X form in chapter 3):
//! 1. a fresh run pre-trains OFENet: `ofenet_pretrain_steps` auxiliary updates on warm-up
//!    batches, then publishes the policy (before that, actors act uniformly at random);
//! 2. until the run has `total_steps` env steps, its `time_limit` is spent, or `stop` is
//!    raised: one batch → one OFENet + one RL update → its new priorities back to the
//!    experience → the policy to the sink every `publish_weights_every` updates; an evaluation
//!    every `eval_every` env steps, at most one per `eval_min_interval_s` seconds (on the
//!    evaluator thread); a checkpoint every `checkpoint_every` env steps or
//!    `checkpoint_every_s` seconds, whichever comes first;
//! 3. a final publish, evaluation and checkpoint, and `summary.json`.
//!
//! A run directory holds `config.toml`, `spec.json`, `metrics.jsonl` (one [`Record`] per
//! evaluation), `checkpoint/` (see [`crate::checkpoint`]) and `summary.json` ([`TrainSummary`]).

use crate::agent::{Agent, UpdateStats};
use crate::checkpoint::{self, CheckpointError, Probe, TrainState};
use crate::config::{ConfigError, EvalOn, LearnerConfig};
use crate::evaluator::{Evaluator, Job};
use crate::metrics::{MetricsWriter, Record};
use apex_proto::wire::{EvalOrder, EvalReport, Progress};
use apex_proto::{Batch, Draw};
use apex_replay::{ReplayBuffer, ReplayError};
use apex_telemetry::{Counter, Gauge, Metrics};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Env(#[from] apex_envs::EnvError),
    #[error(transparent)]
    Replay(#[from] ReplayError),
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    #[error(transparent)]
    Device(#[from] apex_nets::DeviceError),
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
    #[error(transparent)]
    RunDir(#[from] apex_proto::RunDirError),
    #[error("weights: {0}")]
    Weights(String),
    #[error(
        "the final checkpoint was not written ({0}): the newest periodic checkpoint stays, and the training since it is lost"
    )]
    FinalCheckpoint(Box<TrainError>),
}

/// The learner process's exit status when it trained to its end but could not write its final
/// checkpoint: the launcher ends the run rather than restart it into the same full disk.
pub const EXIT_FINAL_CHECKPOINT: u8 = 3;

/// How long the end of a run waits for the report of its final evaluation on an actor.
const FINAL_EVAL_WAIT: Duration = Duration::from_secs(120);

/// How long the end of a run keeps trying to write its final checkpoint (a full disk may be
/// freed meanwhile); a stopped run tries for a second only, so that the stop stays prompt.
const FINAL_RETRY: Duration = Duration::from_secs(30);

pub(crate) fn io(path: &Path) -> impl FnOnce(std::io::Error) -> TrainError + '_ {
    move |source| TrainError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// Where minibatches come from.
pub trait Experience {
    /// Waits for the next minibatch (the warm-up is the source's to collect first); `false`
    /// when `stop` was raised before one came.
    fn next_batch(&mut self, draw: Draw, stop: &AtomicBool) -> Result<bool, TrainError>;
    /// The last batch.
    fn batch(&self) -> &Batch;
    /// Importance-sampling weights of the last batch; `None` = uniform.
    fn weights(&self) -> Option<&[f32]>;
    /// The last batch's new priorities, `|TD error|` per row, after update `grad_step`.
    fn priorities(&mut self, grad_step: u64, td_abs: Vec<f32>) -> Result<(), TrainError>;
    /// Env steps of the run so far (transitions collected).
    fn env_steps(&self) -> u64;
    /// Returns of the training episodes finished since the last call, where the source sees
    /// episodes (the distributed mode's actors report theirs in their own metrics).
    fn finished_returns(&mut self) -> Vec<f64>;
    /// The replay to keep in the checkpoint, where this process owns it; the replay server
    /// keeps its own.
    fn replay(&self) -> Option<&ReplayBuffer>;
    /// The reports of evaluations run on actors that came since the last call.
    fn eval_reports(&mut self) -> Result<Vec<EvalReport>, TrainError> {
        Ok(Vec::new())
    }
}

/// Where the policy goes after updates, with the evaluation actors are to run, if one is due
/// ([`crate::config::EvalOn::Actor`]).
pub trait WeightSink {
    fn publish(&mut self, agent: &Agent, eval: Option<EvalOrder>) -> Result<(), TrainError>;
}

/// Why a run ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum End {
    /// It has `total_steps` env steps.
    Steps,
    /// Its `time_limit` is spent.
    Time,
    /// Ctrl-C, SIGTERM, or the launcher's stop.
    Stopped,
}

/// What a finished run reports (`summary.json`).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainSummary {
    pub run_dir: PathBuf,
    pub ended: End,
    pub env_steps: u64,
    pub grad_steps: u64,
    pub best_eval_return: Option<f64>,
    pub last_eval_return: Option<f64>,
    pub wall_s: f64,
    /// Periodic checkpoints and `metrics.jsonl` lines that could not be written (a full disk,
    /// an I/O error); training went on past each.
    #[serde(default)]
    pub write_failures: u64,
    /// Distributed runs: the processes the launcher restarted after they crashed.
    #[serde(default)]
    pub restarts: Restarts,
    /// Where the evaluations ran.
    #[serde(default)]
    pub evaluated_on: EvalOn,
}

/// Restarts of a distributed run's processes, by role.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Restarts {
    pub replay: u64,
    pub learner: u64,
    pub actors: u64,
}

struct LearnerMetrics {
    grad_steps: Counter,
    env_steps: Gauge,
    critic_loss: Gauge,
    actor_loss: Gauge,
    aux_loss: Gauge,
    alpha: Gauge,
    q_mean: Gauge,
    eval_return: Gauge,
    srank: Gauge,
    write_failures: Counter,
}

impl LearnerMetrics {
    fn new(m: &Metrics) -> Self {
        Self {
            grad_steps: m.counter("apex_learner_grad_steps_total", "RL updates done.", &[]),
            env_steps: m.gauge(
                "apex_learner_env_steps",
                "Transitions collected (env steps of the run).",
                &[],
            ),
            critic_loss: m.gauge(
                "apex_learner_critic_loss",
                "Critic loss of the last update.",
                &[],
            ),
            actor_loss: m.gauge(
                "apex_learner_actor_loss",
                "Actor loss of the last actor update.",
                &[],
            ),
            aux_loss: m.gauge(
                "apex_learner_aux_loss",
                "OFENet auxiliary loss of the last update.",
                &[],
            ),
            alpha: m.gauge("apex_learner_temperature", "SAC temperature alpha.", &[]),
            q_mean: m.gauge("apex_learner_q_mean", "Mean Q1 of the last batch.", &[]),
            eval_return: m.gauge(
                "apex_learner_eval_return",
                "Mean return of the last evaluation.",
                &[],
            ),
            srank: m.gauge(
                "apex_learner_srank",
                "srank_delta of the critic's penultimate features.",
                &[],
            ),
            write_failures: m.counter(
                "apex_learner_write_failures_total",
                "Periodic checkpoints and metrics.jsonl lines that could not be written (disk full, I/O error); training goes on, the previous checkpoint stays.",
                &[],
            ),
        }
    }

    fn record(&self, s: &UpdateStats) {
        self.grad_steps.inc(1);
        self.critic_loss.set(s.critic_loss as f64);
        self.q_mean.set(s.q_mean as f64);
        for (gauge, v) in [
            (&self.actor_loss, s.actor_loss),
            (&self.aux_loss, s.aux_loss),
            (&self.alpha, s.alpha),
        ] {
            if let Some(v) = v {
                gauge.set(v as f64);
            }
        }
    }
}

/// A progress display's callback.
type StatusFn = Box<dyn FnMut(&Progress)>;

/// Rows of the last batch kept in a checkpoint's probe.
const PROBE_ROWS: usize = 8;

pub struct Learner {
    cfg: LearnerConfig,
    run_dir: PathBuf,
    agent: Agent,
    state: TrainState,
    evaluator: Evaluator,
    metrics_file: MetricsWriter,
    m: LearnerMetrics,
    last_stats: Option<UpdateStats>,
    last_eval: Option<f64>,
    /// Grad step of the last evaluation submitted.
    evaluated_at: Option<u64>,
    /// Training episode returns since the last evaluation record.
    train_returns: Vec<f64>,
    write_failures: u64,
    started: Instant,
    on_status: Option<StatusFn>,
}

impl Learner {
    /// The learner of the run in `run_dir`, continuing from `state` (default for a fresh run).
    pub fn new(
        cfg: LearnerConfig,
        run_dir: &Path,
        agent: Agent,
        state: TrainState,
        metrics: &Metrics,
    ) -> Result<Self, TrainError> {
        let path = run_dir.join("metrics.jsonl");
        Ok(Self {
            evaluator: Evaluator::new(&cfg),
            metrics_file: MetricsWriter::append(&path).map_err(io(&path))?,
            m: LearnerMetrics::new(metrics),
            run_dir: run_dir.to_path_buf(),
            last_stats: None,
            last_eval: None,
            evaluated_at: None,
            train_returns: Vec::new(),
            write_failures: 0,
            started: Instant::now(),
            on_status: None,
            agent,
            state,
            cfg,
        })
    }

    /// Calls `f` after every update and evaluation (a progress bar).
    pub fn on_status(mut self, f: impl FnMut(&Progress) + 'static) -> Self {
        self.on_status = Some(Box::new(f));
        self
    }

    /// Trains to `total_steps` env steps or until `stop`; see the module doc.
    pub fn run(
        &mut self,
        exp: &mut dyn Experience,
        sink: &mut dyn WeightSink,
        stop: &AtomicBool,
    ) -> Result<TrainSummary, TrainError> {
        tracing::info!(
            run_dir = %self.run_dir.display(),
            env = %self.cfg.env_id,
            algo = self.cfg.algo.name(),
            ofenet = self.cfg.use_ofenet,
            from_step = self.state.env_steps,
            total = self.cfg.total_steps,
            "training"
        );
        if !self.state.ofenet_pretrained {
            self.pretrain_ofenet(exp, stop)?;
        }
        sink.publish(&self.agent, self.evaluator.order())?;
        let total = self.cfg.total_steps as u64;
        let every = self.cfg.eval_every as u64;
        let next = |steps: u64, every: u64| match every {
            0 => u64::MAX,
            e => (steps / e + 1) * e,
        };
        let mut next_eval = next(self.state.env_steps, every);
        let eval_gap = Duration::from_secs_f64(self.cfg.eval_min_interval_s);
        let mut last_eval: Option<Instant> = None;
        let mut next_ckpt = next(self.state.env_steps, self.cfg.checkpoint_every as u64);
        let every_s = (self.cfg.checkpoint_every_s > 0.0)
            .then(|| Duration::from_secs_f64(self.cfg.checkpoint_every_s));
        let mut last_ckpt = Instant::now();
        let mut end = End::Steps;
        while self.sync(exp) < total {
            if let Some(e) = self.ended(stop) {
                end = e;
                break;
            }
            if !exp.next_batch(Draw::Update, stop)? {
                end = End::Stopped;
                break;
            }
            let mut stats = self.agent.update_weighted(exp.batch(), exp.weights());
            exp.priorities(self.agent.grad_steps, std::mem::take(&mut stats.td_abs))?;
            self.m.record(&stats);
            self.last_stats = Some(stats);
            if self
                .agent
                .grad_steps
                .is_multiple_of(self.cfg.publish_weights_every as u64)
            {
                sink.publish(&self.agent, self.evaluator.order())?;
            }
            let env_steps = self.sync(exp);
            if env_steps >= next_eval && last_eval.is_none_or(|t| t.elapsed() >= eval_gap) {
                self.submit_eval(exp, sink)?;
                last_eval = Some(Instant::now());
                next_eval = next(env_steps, every);
            }
            if env_steps >= next_ckpt || every_s.is_some_and(|t| last_ckpt.elapsed() >= t) {
                // The next point of the schedule tries again; the last good checkpoint stays.
                if let Err(e) = self.checkpoint(exp) {
                    self.write_failed("checkpoint", &e);
                }
                next_ckpt = next(env_steps, self.cfg.checkpoint_every as u64);
                last_ckpt = Instant::now();
            }
            self.collect_evals(exp, None)?;
            self.report();
        }
        match end {
            End::Steps => {}
            End::Time => tracing::info!(
                env_steps = self.state.env_steps,
                "time limit reached: evaluating, checkpointing"
            ),
            End::Stopped => tracing::info!(
                env_steps = self.state.env_steps,
                "stopped: evaluating, checkpointing"
            ),
        }
        if self.evaluated_at != Some(self.agent.grad_steps) {
            self.submit_eval(exp, sink)?;
        }
        sink.publish(&self.agent, self.evaluator.order())?;
        // An actor's evaluation may never come (its host is gone): waited for, not for ever.
        let wait = match end {
            End::Stopped => Duration::from_secs(1),
            End::Steps | End::Time => FINAL_EVAL_WAIT,
        };
        self.collect_evals(exp, Some(wait))?;
        self.final_checkpoint(exp, end)?;
        let summary = TrainSummary {
            run_dir: self.run_dir.clone(),
            ended: end,
            env_steps: self.state.env_steps,
            grad_steps: self.agent.grad_steps,
            best_eval_return: self.state.best_eval_return,
            last_eval_return: self.last_eval,
            wall_s: self.wall_s(),
            write_failures: self.write_failures,
            restarts: Restarts::default(),
            evaluated_on: self.cfg.eval_on,
        };
        let path = self.run_dir.join("summary.json");
        let json = serde_json::to_string_pretty(&summary).unwrap_or_default();
        apex_proto::write_atomic(&path, json).map_err(io(&path))?;
        Ok(summary)
    }

    /// OFENet pre-training on the warm-up data (thesis: 10k updates before RL starts).
    fn pretrain_ofenet(
        &mut self,
        exp: &mut dyn Experience,
        stop: &AtomicBool,
    ) -> Result<(), TrainError> {
        if self.agent.uses_ofenet() {
            let mut last = None;
            let steps = self.cfg.ofenet_pretrain_steps;
            for i in 0..steps {
                // A stop is honoured between any two steps, not only while a batch is awaited.
                if self.ended(stop).is_some() || !exp.next_batch(Draw::Pretrain, stop)? {
                    return Ok(());
                }
                if i == 0 {
                    tracing::info!(steps, "pre-training OFENet on the warm-up data");
                }
                last = self.agent.aux_update(exp.batch());
            }
            tracing::info!(steps, aux_loss = ?last, "OFENet pre-trained");
        }
        self.state.ofenet_pretrained = true;
        Ok(())
    }

    /// Takes the experience's counts into the run state; returns the env steps.
    fn sync(&mut self, exp: &mut dyn Experience) -> u64 {
        self.state.env_steps = self.state.env_steps.max(exp.env_steps());
        self.m.env_steps.set(self.state.env_steps as f64);
        self.state.env_steps
    }

    fn wall_s(&self) -> f64 {
        self.state.wall_s + self.started.elapsed().as_secs_f64()
    }

    /// Why the run should end now, before its steps are done.
    fn ended(&self, stop: &AtomicBool) -> Option<End> {
        if stop.load(Ordering::Relaxed) {
            Some(End::Stopped)
        } else if self.out_of_time() {
            Some(End::Time)
        } else {
            None
        }
    }

    fn out_of_time(&self) -> bool {
        (self.cfg.time_limit).is_some_and(|t| self.wall_s() >= t.as_secs_f64())
    }

    fn report(&mut self) {
        if let Some(f) = &mut self.on_status {
            f(&Progress {
                env_steps: self.state.env_steps,
                grad_steps: self.agent.grad_steps,
                last_eval_return: self.last_eval,
                best_eval_return: self.state.best_eval_return,
            });
        }
    }

    fn submit_eval(
        &mut self,
        exp: &mut dyn Experience,
        sink: &mut dyn WeightSink,
    ) -> Result<(), TrainError> {
        self.evaluated_at = Some(self.agent.grad_steps);
        let batch = exp.batch();
        let srank = if batch.n > 0 {
            self.agent.srank(batch)
        } else {
            0
        };
        self.m.srank.set(srank as f64);
        let returns = exp.finished_returns();
        self.state.episodes += returns.len() as u64;
        self.train_returns.extend(returns);
        let job = Job {
            env_steps: self.state.env_steps,
            grad_steps: self.agent.grad_steps,
            srank,
        };
        let before = self.evaluator.order();
        self.evaluator.submit(job, || self.agent.policy());
        // A new order goes out with these weights at once, not at the next broadcast.
        if self.evaluator.order() != before {
            sink.publish(&self.agent, self.evaluator.order())?;
        }
        Ok(())
    }

    fn collect_evals(
        &mut self,
        exp: &mut dyn Experience,
        wait: Option<Duration>,
    ) -> Result<(), TrainError> {
        for e in self.evaluator.poll(exp, wait)? {
            let result = match e.result {
                Ok(r) => r,
                Err(err) => {
                    tracing::error!(error = %err, "evaluation failed");
                    continue;
                }
            };
            let train_return = (!self.train_returns.is_empty())
                .then(|| self.train_returns.iter().sum::<f64>() / self.train_returns.len() as f64);
            self.train_returns.clear();
            let record = Record {
                train_return,
                episodes: self.state.episodes,
                ..Record::new(
                    e.job.env_steps,
                    e.job.grad_steps,
                    self.agent.aux_steps,
                    self.wall_s(),
                    &result,
                    e.job.srank,
                    self.last_stats.as_ref(),
                )
            };
            if let Err(e) = self.metrics_file.write(&record) {
                let path = self.run_dir.join("metrics.jsonl");
                self.write_failed("metrics line", &io(&path)(e));
            }
            self.m.eval_return.set(result.mean);
            self.last_eval = Some(result.mean);
            let best = self
                .state
                .best_eval_return
                .map_or(result.mean, |b| b.max(result.mean));
            self.state.best_eval_return = Some(best);
            tracing::info!(
                env_steps = e.job.env_steps,
                grad_steps = e.job.grad_steps,
                eval_return = format!("{:.1} ± {:.1}", result.mean, result.std),
                srank = e.job.srank,
                env_steps_per_s = format!("{:.0}", record.env_steps_per_s),
                "evaluation"
            );
            self.report();
        }
        Ok(())
    }

    /// A write the run goes on without: logged, counted in `/metrics` and in the summary.
    fn write_failed(&mut self, what: &str, error: &dyn std::fmt::Display) {
        self.count_write_failure();
        tracing::warn!(%error, failures = self.write_failures, "{what} not written; training goes on");
    }

    fn count_write_failure(&mut self) {
        self.write_failures += 1;
        self.m.write_failures.inc(1);
    }

    /// The end's checkpoint, tried again with backoff for [`FINAL_RETRY`].
    fn final_checkpoint(&mut self, exp: &mut dyn Experience, end: End) -> Result<(), TrainError> {
        let limit = match end {
            End::Stopped => Duration::from_secs(1),
            End::Steps | End::Time => FINAL_RETRY,
        };
        let (start, mut wait) = (Instant::now(), Duration::from_millis(250));
        loop {
            match self.checkpoint(exp) {
                Ok(()) => return Ok(()),
                Err(e) if start.elapsed() + wait < limit => {
                    self.count_write_failure();
                    tracing::warn!(error = %e, retry_in = ?wait, "final checkpoint not written");
                    std::thread::sleep(wait);
                    wait = (wait * 2).min(Duration::from_secs(5));
                }
                Err(e) => return Err(TrainError::FinalCheckpoint(Box::new(e))),
            }
        }
    }

    /// Writes `checkpoint/`, with a probe of the current policy on the last batch's
    /// observations and the experience's replay where this process owns it.
    fn checkpoint(&mut self, exp: &mut dyn Experience) -> Result<(), TrainError> {
        let batch = exp.batch();
        let d = self.agent.obs_dim;
        let obs = match exp.replay() {
            // No batch was drawn yet (a run shorter than its warm-up): the replay's first rows.
            Some(replay) if batch.n == 0 => replay.first_observations(PROBE_ROWS),
            _ => batch.obs[..batch.n.min(PROBE_ROWS) * d].to_vec(),
        };
        let actions = self.agent.policy().act(&obs, None);
        let state = TrainState {
            grad_steps: self.agent.grad_steps,
            aux_steps: self.agent.aux_steps,
            wall_s: self.wall_s(),
            probe: Probe { obs, actions },
            ..self.state.clone()
        };
        checkpoint::save(
            &self.run_dir.join("checkpoint"),
            &self.agent,
            exp.replay(),
            &state,
        )?;
        Ok(())
    }
}
