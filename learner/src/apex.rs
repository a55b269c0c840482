//! The learner of the distributed (Ape-X) mode, the `apex-learner` process: minibatches come
//! from the replay server, prefetched so sampling overlaps the update; new priorities go back
//! after every update; the policy's weights are broadcast every `publish_weights_every` grad
//! steps; an evaluator thread runs the evaluation episodes beside the updates.
//!
//! The run ends when the replay has taken `total_steps` transitions (env steps, as in the
//! single-process mode). Before RL starts, OFENet is pre-trained on the warm-up data, which
//! the actors collect with uniform random actions until the first weights arrive.

use crate::agent::{Agent, UpdateStats};
use crate::checkpoint::{self, Probe, TrainState};
use crate::config::TrainConfig;
use crate::metrics::{MetricsWriter, Record};
use crate::trainer::{TrainError, TrainSummary};
use apex_actor::{EvalResult, evaluate};
use apex_envs::make;
use apex_nets::{Policy, device};
use apex_proto::wire::{Expect, PriorityUpdate, Role, SampleReply, SampleRequest, WeightSnapshot};
use apex_proto::{RunId, RunSpec, Service};
use apex_replay::{Batch, ReplayBuffer};
use apex_telemetry::{Counter, Gauge, Metrics};
use apex_transport::{Link, Receiver, Sender, Wake};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// How long the learner waits for the replay server to come up.
const CONNECT_TIMEOUT: Duration = Duration::from_secs(60);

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
    published: Counter,
    wait_s: Gauge,
}

impl LearnerMetrics {
    fn new(m: &Metrics) -> Self {
        Self {
            grad_steps: m.counter("apex_learner_grad_steps_total", "RL updates done.", &[]),
            env_steps: m.gauge(
                "apex_learner_env_steps",
                "Transitions the replay has taken (env steps of the run).",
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
            published: m.counter(
                "apex_learner_weights_published_total",
                "Weight snapshots broadcast.",
                &[],
            ),
            wait_s: m.gauge(
                "apex_learner_sample_wait_seconds",
                "Seconds spent waiting for minibatches, in total.",
                &[],
            ),
        }
    }
}

/// A finished evaluation, from the evaluator thread.
struct Evaluated {
    env_steps: u64,
    grad_steps: u64,
    srank: usize,
    result: Result<EvalResult, String>,
}

struct Job {
    policy: Policy,
    env_steps: u64,
    grad_steps: u64,
    srank: usize,
}

/// Runs evaluation episodes on its own thread so updates go on meanwhile.
struct Evaluator {
    jobs: Option<mpsc::Sender<Job>>,
    results: mpsc::Receiver<Evaluated>,
    thread: Option<std::thread::JoinHandle<()>>,
    in_flight: usize,
}

impl Evaluator {
    fn new(cfg: &TrainConfig) -> Self {
        let (jobs, rx) = mpsc::channel::<Job>();
        let (tx, results) = mpsc::channel();
        let (id, episodes, seed) = (cfg.env_id.clone(), cfg.eval_episodes, cfg.eval_seed());
        let thread = std::thread::Builder::new()
            .name("evaluator".into())
            .spawn(move || {
                for job in rx {
                    let result = evaluate(&job.policy, || make(&id), episodes, seed)
                        .map_err(|e| e.to_string());
                    let done = Evaluated {
                        env_steps: job.env_steps,
                        grad_steps: job.grad_steps,
                        srank: job.srank,
                        result,
                    };
                    if tx.send(done).is_err() {
                        break;
                    }
                }
            })
            .ok();
        Self {
            jobs: Some(jobs),
            results,
            thread,
            in_flight: 0,
        }
    }

    fn submit(&mut self, job: Job) {
        // One evaluation running and one waiting at most: a backlog would only slow updates.
        if self.in_flight < 2
            && let Some(jobs) = &self.jobs
            && jobs.send(job).is_ok()
        {
            self.in_flight += 1;
        }
    }

    fn poll(&mut self, block: bool) -> Vec<Evaluated> {
        let mut out = Vec::new();
        if block {
            while self.in_flight > out.len() {
                match self.results.recv() {
                    Ok(r) => out.push(r),
                    Err(_) => break,
                }
            }
        }
        out.extend(self.results.try_iter());
        self.in_flight -= out.len().min(self.in_flight);
        out
    }
}

impl Drop for Evaluator {
    fn drop(&mut self) {
        self.jobs = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

pub struct ApexLearner {
    cfg: TrainConfig,
    run_dir: PathBuf,
    run: u64,
    expect: Expect,
    agent: Agent,
    requests: Sender,
    replies: Receiver,
    priorities: Sender,
    weights: Sender,
    wake: Wake,
    outstanding: usize,
    seq: u64,
    buf: Vec<u8>,
    reply: Option<SampleReply>,
    batch: Batch,
    env_steps: u64,
    best: Option<f64>,
    last_eval: Option<f64>,
    last_stats: Option<UpdateStats>,
    /// Grad step of the last evaluation submitted.
    evaluated_at: Option<u64>,
    evaluator: Evaluator,
    metrics_file: MetricsWriter,
    m: LearnerMetrics,
    started: Instant,
    /// Wall time of the run before this process (resumed runs).
    wall_before: f64,
    waited: Duration,
    _link: Link,
}

impl ApexLearner {
    /// The learner of the run in `run_dir` (its `config.toml` and `spec.json`); with
    /// `resume`, its networks, optimisers and counters come from the run's checkpoint.
    pub fn new(
        run_dir: &Path,
        run: &RunId,
        metrics: &Metrics,
        resume: bool,
    ) -> Result<Self, TrainError> {
        let cfg = TrainConfig::from_file(&run_dir.join("config.toml"))?;
        cfg.validate()?;
        let spec: RunSpec = make(&cfg.env_id)?.spec().clone();
        let (d, a) = (spec.obs_dim(), spec.act_dim());
        let (agent, state) = if resume {
            let dir = checkpoint::find(run_dir)
                .ok_or_else(|| TrainError::NoCheckpoint(run_dir.display().to_string()))?;
            let restored = checkpoint::restore(&dir)?;
            (restored.agent, Some(restored.state))
        } else {
            (Agent::new(&cfg, d, a, device(cfg.device)?), None)
        };
        let resumed = state.as_ref();
        let link = Link::new(run, &cfg.transport, "apex-learner")?;
        let metrics_path = run_dir.join("metrics.jsonl");
        Ok(Self {
            requests: link.sender(Service::SampleRequest)?,
            replies: link.receiver(Service::SampleReply)?,
            priorities: link.sender(Service::Priorities)?,
            weights: link.sender(Service::Weights)?,
            wake: link.wake(Role::Learner)?,
            _link: link,
            run: run.hash(),
            expect: Expect {
                run: run.hash(),
                obs_dim: d,
                act_dim: a,
            },
            evaluator: Evaluator::new(&cfg),
            metrics_file: MetricsWriter::append(&metrics_path).map_err(|source| {
                TrainError::Io {
                    path: metrics_path.display().to_string(),
                    source,
                }
            })?,
            m: LearnerMetrics::new(metrics),
            run_dir: run_dir.to_path_buf(),
            agent,
            outstanding: 0,
            seq: 0,
            buf: Vec::new(),
            reply: None,
            batch: Batch::default(),
            env_steps: resumed.map_or(0, |s| s.env_steps),
            best: resumed.and_then(|s| s.best_eval_return),
            wall_before: resumed.map_or(0.0, |s| s.wall_s),
            last_eval: None,
            last_stats: None,
            evaluated_at: None,
            started: Instant::now(),
            waited: Duration::ZERO,
            cfg,
        })
    }

    pub fn config(&self) -> &TrainConfig {
        &self.cfg
    }

    /// Trains until the replay has taken `total_steps` transitions or `stop` is set; then
    /// evaluates, checkpoints and writes `summary.json`.
    pub fn run(&mut self, stop: &AtomicBool) -> Result<TrainSummary, TrainError> {
        self.requests.wait_for_receivers(1, CONNECT_TIMEOUT)?;
        self.priorities.wait_for_receivers(1, CONNECT_TIMEOUT)?;
        tracing::info!(
            env = %self.cfg.env_id,
            total = self.cfg.total_steps,
            from_step = self.env_steps,
            "learner connected"
        );
        // A resumed learner's OFENet was pre-trained in its first session.
        if self.agent.uses_ofenet() && self.agent.grad_steps == 0 {
            let mut last = None;
            for _ in 0..self.cfg.ofenet_pretrain_steps {
                if !self.next_batch(stop)? {
                    break;
                }
                last = self.agent.aux_update(&self.batch);
            }
            tracing::info!(steps = self.cfg.ofenet_pretrain_steps, aux_loss = ?last, "OFENet pre-trained");
        }
        self.publish()?;
        let total = self.cfg.total_steps as u64;
        let every = self.cfg.eval_every as u64;
        let mut next_eval = (self.env_steps / every + 1) * every;
        let mut next_ckpt = match self.cfg.checkpoint_every as u64 {
            0 => u64::MAX,
            c => (self.env_steps / c + 1) * c,
        };
        while self.env_steps < total && !stop.load(Ordering::Relaxed) {
            if !self.next_batch(stop)? {
                break;
            }
            let Some(reply) = self.reply.take() else {
                break;
            };
            let mut stats = self
                .agent
                .update_weighted(&self.batch, Some(&reply.weights));
            PriorityUpdate {
                seq: self.agent.grad_steps,
                keys: reply.keys,
                priorities: std::mem::take(&mut stats.td_abs),
            }
            .encode(self.run, &mut self.buf)?;
            self.priorities.send(&self.buf)?;
            self.record_stats(&stats);
            self.last_stats = Some(stats);
            if self
                .agent
                .grad_steps
                .is_multiple_of(self.cfg.publish_weights_every as u64)
            {
                self.publish()?;
            }
            if self.env_steps >= next_eval {
                self.submit_eval();
                next_eval = (self.env_steps / every + 1) * every;
            }
            if self.env_steps >= next_ckpt {
                self.checkpoint()?;
                next_ckpt = (self.env_steps / self.cfg.checkpoint_every as u64 + 1)
                    * self.cfg.checkpoint_every as u64;
            }
            self.collect_evals(false)?;
        }
        self.publish()?;
        if self.evaluated_at != Some(self.agent.grad_steps) {
            self.submit_eval();
        }
        self.collect_evals(true)?;
        self.checkpoint()?;
        let summary = TrainSummary {
            run_dir: self.run_dir.clone(),
            env_steps: self.env_steps,
            grad_steps: self.agent.grad_steps,
            best_eval_return: self.best,
            last_eval_return: self.last_eval,
            wall_s: self.wall_s(),
        };
        let path = self.run_dir.join("summary.json");
        let json = serde_json::to_string_pretty(&summary).unwrap_or_default();
        std::fs::write(&path, json).map_err(|source| TrainError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Ok(summary)
    }

    /// Waits for the next minibatch into `self.batch` (keeping `sample_prefetch` requested
    /// ahead); `false` when `stop` was set first.
    fn next_batch(&mut self, stop: &AtomicBool) -> Result<bool, TrainError> {
        while self.outstanding < self.cfg.sample_prefetch {
            SampleRequest {
                seq: self.seq,
                batch_size: self.cfg.batch_size as u32,
                batches: 1,
            }
            .encode(self.run, &mut self.buf);
            self.requests.send(&self.buf)?;
            self.seq += 1;
            self.outstanding += 1;
        }
        let start = Instant::now();
        loop {
            let mut got = None;
            self.replies
                .take_one(|b| got = Some(SampleReply::decode(b, &self.expect)))?;
            match got {
                Some(Ok(mut reply)) => {
                    self.outstanding -= 1;
                    self.env_steps = self.env_steps.max(reply.inserted);
                    self.m.env_steps.set(self.env_steps as f64);
                    let take = std::mem::take::<Vec<f32>>;
                    self.batch = Batch {
                        n: reply.len(),
                        obs: take(&mut reply.obs),
                        action: take(&mut reply.action),
                        reward: take(&mut reply.reward),
                        next_obs: take(&mut reply.next_obs),
                        done: take(&mut reply.done),
                    };
                    self.reply = Some(reply);
                    self.waited += start.elapsed();
                    self.m.wait_s.set(self.waited.as_secs_f64());
                    return Ok(true);
                }
                Some(Err(e)) => {
                    // The replay is ours; a bad reply is a bug worth a loud line, not a crash.
                    self.outstanding -= 1;
                    tracing::error!(error = %e, "bad sample reply dropped");
                }
                None => {
                    if stop.load(Ordering::Relaxed) {
                        return Ok(false);
                    }
                    self.wake.wait(Duration::from_millis(20))?;
                }
            }
        }
    }

    fn wall_s(&self) -> f64 {
        self.wall_before + self.started.elapsed().as_secs_f64()
    }

    fn publish(&mut self) -> Result<(), TrainError> {
        let spec = self.agent.policy_spec();
        let bytes = self
            .agent
            .policy()
            .to_bytes(&spec)
            .map_err(|e| TrainError::Weights(e.to_string()))?;
        WeightSnapshot {
            version: self.agent.grad_steps,
            config_hash: spec.hash(),
            safetensors: bytes,
        }
        .encode(self.run, &mut self.buf);
        self.weights.refresh()?;
        self.weights.send(&self.buf)?;
        self.m.published.inc(1);
        Ok(())
    }

    fn record_stats(&self, s: &UpdateStats) {
        self.m.grad_steps.inc(1);
        self.m.critic_loss.set(s.critic_loss as f64);
        self.m.q_mean.set(s.q_mean as f64);
        if let Some(v) = s.actor_loss {
            self.m.actor_loss.set(v as f64);
        }
        if let Some(v) = s.aux_loss {
            self.m.aux_loss.set(v as f64);
        }
        if let Some(v) = s.alpha {
            self.m.alpha.set(v as f64);
        }
    }

    fn submit_eval(&mut self) {
        self.evaluated_at = Some(self.agent.grad_steps);
        let srank = if self.batch.n > 0 {
            self.agent.srank(&self.batch)
        } else {
            0
        };
        self.m.srank.set(srank as f64);
        self.evaluator.submit(Job {
            policy: self.agent.policy(),
            env_steps: self.env_steps,
            grad_steps: self.agent.grad_steps,
            srank,
        });
    }

    fn collect_evals(&mut self, block: bool) -> Result<(), TrainError> {
        for e in self.evaluator.poll(block) {
            let result = match e.result {
                Ok(r) => r,
                Err(err) => {
                    tracing::error!(error = %err, "evaluation failed");
                    continue;
                }
            };
            let wall_s = self.wall_s();
            let record = Record::new(
                e.env_steps,
                e.grad_steps,
                self.agent.aux_steps,
                wall_s,
                &result,
                e.srank,
                self.last_stats.as_ref(),
            );
            let path = self.run_dir.join("metrics.jsonl");
            self.metrics_file
                .write(&record)
                .map_err(|source| TrainError::Io {
                    path: path.display().to_string(),
                    source,
                })?;
            self.m.eval_return.set(result.mean);
            self.last_eval = Some(result.mean);
            self.best = Some(self.best.map_or(result.mean, |b| b.max(result.mean)));
            tracing::info!(
                env_steps = e.env_steps,
                grad_steps = e.grad_steps,
                eval_return = format!("{:.1} ± {:.1}", result.mean, result.std),
                srank = e.srank,
                env_steps_per_s = format!("{:.0}", record.env_steps_per_s),
                "evaluation"
            );
        }
        Ok(())
    }

    /// The checkpoint of the single-process mode, without the replay: the replay server owns
    /// the data in this mode and snapshots it itself (`replay.safetensors` in the run dir).
    fn checkpoint(&mut self) -> Result<(), TrainError> {
        let d = self.agent.obs_dim;
        let rows = self.batch.n.min(8);
        let obs = self.batch.obs[..rows * d].to_vec();
        let actions = self.agent.policy().act(&obs, None);
        let state = TrainState {
            env_steps: self.env_steps,
            grad_steps: self.agent.grad_steps,
            aux_steps: self.agent.aux_steps,
            episodes: 0,
            ofenet_pretrained: true,
            best_eval_return: self.best,
            wall_s: self.wall_s(),
            probe: Probe { obs, actions },
        };
        let empty = ReplayBuffer::new(1, d, self.agent.act_dim)?;
        checkpoint::save(
            &self.run_dir.join("checkpoint"),
            &self.agent,
            &empty,
            &state,
        )?;
        Ok(())
    }
}
