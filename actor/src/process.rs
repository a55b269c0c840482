//! The `apex-actor` process of the distributed mode: N_env environments stepped with one
//! batched policy forward per step, transitions buffered locally and sent to the replay in
//! batches, and the newest weights picked up between steps.
//!
//! Until the first weights arrive the actor acts uniformly at random (the warm-up); after
//! that it always acts with the newest snapshot the learner published: the weights service
//! keeps one message per actor and overwrites it, so a slow actor skips versions rather than
//! queueing stale ones.

use crate::{Collector, Exploration};
use apex_envs::{EnvError, VecEnv, make};
use apex_nets::{OfenetConfig, Policy, PolicyError, PolicySpec, TorsoConfig};
use apex_proto::TransitionBuf;
use apex_proto::wire::{Heartbeat, Hello, Role, TransitionBatch, WeightSnapshot, WireError};
use apex_proto::{Algo, RunDir, RunDirError, RunId, Service};
use apex_telemetry::{Counter, Gauge, Metrics};
use apex_transport::{Link, Receiver, Sender, TransportConfig, TransportError};
use serde::{Deserialize, Serialize};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// The actors' part of the run config (`[actors]`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ActorsConfig {
    /// Actor processes `apex train` starts.
    pub count: usize,
    /// Environments per actor process, stepped together.
    pub envs_per_actor: usize,
    /// Transitions collected before they are sent as one batch.
    pub flush_rows: usize,
    /// Steps (of all envs together) between heartbeats.
    pub heartbeat_every: usize,
    /// TD3 exploration noise of actor `i` of `N`: `σ_i = base^(1 + α·i/(N−1))`, Ape-X's ladder
    /// (Horgan et al. 2018, with their ε = 0.4, α = 7); SAC samples its own policy instead.
    pub noise_base: f64,
    pub noise_alpha: f64,
}

impl Default for ActorsConfig {
    fn default() -> Self {
        Self {
            count: 2,
            envs_per_actor: 4,
            flush_rows: 64,
            heartbeat_every: 100,
            noise_base: 0.4,
            noise_alpha: 7.0,
        }
    }
}

impl ActorsConfig {
    /// Ape-X's per-actor noise scale.
    pub fn sigma(&self, actor: usize) -> f64 {
        let n = self.count.max(1);
        let frac = if n == 1 {
            0.0
        } else {
            actor as f64 / (n - 1) as f64
        };
        self.noise_base.powf(1.0 + self.noise_alpha * frac)
    }

    /// Actor `i`'s seed, derived from the run seed so every actor explores differently and
    /// a restarted actor does not replay its predecessor's episodes.
    pub fn seed(run_seed: u64, actor: u32, incarnation: u64) -> u64 {
        run_seed
            .wrapping_add(0x9e37_79b9_7f4a_7c15u64.wrapping_mul(actor as u64 + 1))
            .wrapping_add(incarnation.wrapping_mul(0xbf58_476d_1ce4_e5b9))
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ActorError {
    #[error(transparent)]
    RunDir(#[from] RunDirError),
    #[error(transparent)]
    Env(#[from] EnvError),
    #[error(transparent)]
    Transport(#[from] TransportError),
    #[error(transparent)]
    Wire(#[from] WireError),
    #[error("{0}")]
    Mismatch(String),
}

/// The keys of the run config an actor reads besides its sections: the algorithm (its
/// exploration), the seed and the networks it loads weights into. Required: the run's
/// resolved `config.toml` always has them, and their defaults live with the learner. The env
/// is `spec.json`'s.
#[derive(Debug, Deserialize)]
struct ActorRun {
    algo: Algo,
    seed: u64,
    use_ofenet: bool,
    ofenet: OfenetConfig,
    actor: TorsoConfig,
}

struct ActorMetrics {
    env_steps: Counter,
    episodes: Counter,
    sent: Counter,
    batches: Counter,
    version: Gauge,
    refreshes: Counter,
    bad_weights: Counter,
    episode_return: Gauge,
}

impl ActorMetrics {
    fn new(m: &Metrics) -> Self {
        Self {
            env_steps: m.counter(
                "apex_actor_env_steps_total",
                "Env steps taken (all envs).",
                &[],
            ),
            episodes: m.counter("apex_actor_episodes_total", "Episodes finished.", &[]),
            sent: m.counter(
                "apex_actor_transitions_sent_total",
                "Transitions sent to the replay.",
                &[],
            ),
            batches: m.counter(
                "apex_actor_batches_sent_total",
                "Transition batches sent.",
                &[],
            ),
            version: m.gauge(
                "apex_actor_weight_version",
                "Learner grad step of the weights acted with (NaN: random warm-up).",
                &[],
            ),
            refreshes: m.counter(
                "apex_actor_weight_refreshes_total",
                "Weight snapshots loaded.",
                &[],
            ),
            bad_weights: m.counter(
                "apex_actor_weights_rejected_total",
                "Weight snapshots refused (corrupt or for other networks).",
                &[],
            ),
            episode_return: m.gauge(
                "apex_actor_episode_return",
                "Return of the last finished episode.",
                &[],
            ),
        }
    }
}

pub struct ActorProcess {
    id: u32,
    run: u64,
    collector: Collector,
    transitions: Sender,
    weights: Receiver,
    control: Sender,
    policy: Option<Policy>,
    version: Option<u64>,
    /// Of the networks this actor's config describes: weights for others are refused.
    net_hash: u64,
    cfg: ActorsConfig,
    /// Transitions not sent yet, and the number of the batch they will go out as.
    batch: TransitionBuf,
    seq: u64,
    buf: Vec<u8>,
    obs_dim: usize,
    act_dim: usize,
    steps: u64,
    m: ActorMetrics,
    _link: Link,
}

impl ActorProcess {
    /// Connects actor `id` to the run and waits (up to `connect_timeout`) for the replay, so
    /// its first batch is not lost. `incarnation` counts restarts of this actor.
    pub fn new(
        run_dir: &RunDir,
        run: &RunId,
        id: u32,
        incarnation: u64,
        metrics: &Metrics,
        connect_timeout: Duration,
    ) -> Result<Self, ActorError> {
        let cfg: ActorsConfig = run_dir.section("actors")?;
        let transport: TransportConfig = run_dir.section("transport")?;
        let run_cfg: ActorRun = run_dir.top_level()?;
        let spec = &run_dir.spec;
        let env_id = spec.env_id.clone();
        let seed = ActorsConfig::seed(run_cfg.seed, id, incarnation);
        let exploration = match run_cfg.algo {
            Algo::Sac => Exploration::Sample,
            Algo::Td3 => Exploration::Gaussian {
                sigma: cfg.sigma(id as usize) as f32,
            },
        };
        let envs = VecEnv::new(cfg.envs_per_actor.max(1), seed, || make(&env_id))?;
        // This build's env must be the one the run was started with.
        if envs.spec() != spec {
            return Err(ActorError::Mismatch(format!(
                "this build's {env_id} is {:?}; the run's spec.json says {spec:?}",
                envs.spec()
            )));
        }
        let net = PolicySpec {
            kind: run_cfg.algo.into(),
            obs_dim: spec.obs_dim(),
            act_dim: spec.act_dim(),
            ofenet: run_cfg.use_ofenet.then_some(run_cfg.ofenet),
            actor: run_cfg.actor,
        };
        let link = Link::new(run, &transport, &format!("apex-actor-{id}"))?;
        let transitions = link.sender(Service::Transitions)?;
        let control = link.sender(Service::Control)?;
        let weights = link.receiver(Service::Weights)?;
        transitions.wait_for_receivers(1, connect_timeout)?;
        let mut buf = Vec::new();
        Hello {
            role: Role::Actor,
            id,
            pid: std::process::id(),
            spec_hash: spec.hash(),
            net_hash: net.hash(),
        }
        .encode(run.hash(), &mut buf);
        control.send(&buf)?;
        let (obs_dim, act_dim) = (run_dir.spec.obs_dim(), run_dir.spec.act_dim());
        tracing::info!(
            actor = id,
            envs = cfg.envs_per_actor,
            ?exploration,
            "actor connected"
        );
        Ok(Self {
            id,
            run: run.hash(),
            collector: Collector::new(envs, exploration, seed ^ 0xac70),
            transitions,
            weights,
            control,
            policy: None,
            version: None,
            batch: TransitionBuf::default(),
            seq: 0,
            net_hash: net.hash(),
            buf,
            obs_dim,
            act_dim,
            steps: 0,
            m: ActorMetrics::new(metrics),
            cfg,
            _link: link,
        })
    }

    /// Acts until `stop` is set, then sends what it holds. A send cut short by the stop
    /// signal (the actor was waiting on a full replay queue) ends the run quietly.
    pub fn run(&mut self, stop: &AtomicBool) -> Result<(), ActorError> {
        let stopping = || stop.load(Ordering::Relaxed);
        while !stopping() {
            self.refresh_weights();
            match self.step() {
                Err(ActorError::Transport(_)) if stopping() => return Ok(()),
                r => r?,
            }
        }
        match self.flush() {
            Err(ActorError::Transport(e)) => {
                tracing::info!(error = %e, "last batch not delivered: the replay is stopping too");
                Ok(())
            }
            r => r,
        }
    }

    /// Loads the newest weight snapshot, if one arrived; a bad one is counted and skipped.
    fn refresh_weights(&mut self) {
        // Decoded in place: the one copy out of shared memory is the one the loader keeps.
        let (run, net_hash) = (self.run, self.net_hash);
        let mut newest = None;
        let drained = self.weights.drain(|b| {
            newest = Some(
                WeightSnapshot::view(b, run, Some(net_hash))
                    .map(|w| (w.version, w.safetensors.to_vec())),
            )
        });
        if let Err(e) = drained {
            tracing::warn!(error = %e, "weights receive failed");
        }
        let Some(snapshot) = newest else { return };
        let loaded = snapshot
            .map_err(|e| e.to_string())
            .and_then(|(version, bytes)| {
                let device = apex_nets::burn::tensor::Device::flex();
                let (policy, _) =
                    Policy::from_bytes(bytes, &device).map_err(|e: PolicyError| e.to_string())?;
                Ok((version, policy))
            });
        match loaded {
            Ok((version, policy)) => {
                if self.version.is_none() {
                    tracing::info!(
                        actor = self.id,
                        version,
                        "first weights: acting with the policy"
                    );
                }
                self.policy = Some(policy);
                self.version = Some(version);
                self.m.version.set(version as f64);
                self.m.refreshes.inc(1);
            }
            Err(e) => {
                self.m.bad_weights.inc(1);
                tracing::warn!(actor = self.id, error = %e, "weights refused");
            }
        }
    }

    fn step(&mut self) -> Result<(), ActorError> {
        let t = self.collector.step(self.policy.as_ref())?;
        let n = t.len();
        self.batch.extend(&t);
        let finished = self.collector.finished();
        for &(_, ret, _) in finished {
            self.m.episode_return.set(ret);
        }
        self.m.episodes.inc(finished.len() as u64);
        self.m.env_steps.inc(n as u64);
        self.steps += 1;
        if self.batch.len() >= self.cfg.flush_rows {
            self.flush()?;
        }
        if self
            .steps
            .is_multiple_of(self.cfg.heartbeat_every.max(1) as u64)
        {
            let hb = Heartbeat {
                actor: self.id,
                seq: self.steps,
                env_steps: self.m.env_steps.get(),
                weight_version: self.version.unwrap_or(0),
            };
            hb.encode(self.run, &mut self.buf);
            self.control.send(&self.buf)?;
        }
        Ok(())
    }

    /// Sends the buffered transitions as one batch (waits while the replay's queue is full).
    fn flush(&mut self) -> Result<(), ActorError> {
        if self.batch.is_empty() {
            return Ok(());
        }
        TransitionBatch {
            actor: self.id,
            seq: self.seq,
            rows: self.batch.rows(),
            priority: None,
        }
        .encode(self.run, self.obs_dim, self.act_dim, &mut self.buf)?;
        self.transitions.send(&self.buf)?;
        self.m.sent.inc(self.batch.len() as u64);
        self.m.batches.inc(1);
        self.seq += 1;
        self.batch.clear();
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_noise_ladder_spans_base_to_base_to_the_1_plus_alpha() {
        let c = ActorsConfig {
            count: 8,
            ..Default::default()
        };
        assert!((c.sigma(0) - 0.4).abs() < 1e-12);
        assert!((c.sigma(7) - 0.4f64.powi(8)).abs() < 1e-12);
        assert!(c.sigma(3) < c.sigma(2));
        let one = ActorsConfig {
            count: 1,
            ..Default::default()
        };
        assert!((one.sigma(0) - 0.4).abs() < 1e-12);
        assert_ne!(ActorsConfig::seed(0, 1, 0), ActorsConfig::seed(0, 2, 0));
        assert_ne!(ActorsConfig::seed(0, 1, 0), ActorsConfig::seed(0, 1, 1));
    }
}
