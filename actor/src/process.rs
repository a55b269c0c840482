//! The `apex-actor` process of the distributed mode: N_env environments stepped with one
//! batched policy forward per step, transitions buffered locally and sent to the replay in
//! batches, and the newest weights picked up between steps.
//!
//! Until the first weights arrive the actor acts uniformly at random (the warm-up); after
//! that it always acts with the newest snapshot the learner published: the weights service
//! keeps one message per actor and overwrites it, so a slow actor skips versions rather than
//! queueing stale ones.

use crate::ext_env::{ExtEnv, served_name};
use crate::outbox::{Outbox, SpoolFull};
use crate::patience::Patience;
use crate::{Collected, Collector, Evaluation, Exploration};
use apex_envs::{BatchEnv, EnvError, VecEnv, make};
use apex_nets::{OfenetConfig, Policy, PolicyError, PolicySpec, TorsoConfig};
use apex_proto::TransitionBuf;
use apex_proto::wire::{
    EvalOrder, EvalReport, Heartbeat, Hello, IN_USE, MAX_BATCH_ROWS, Role, RunInfo, Stop,
    TransitionBatch, WeightSnapshot, WireError,
};
use apex_proto::{Algo, RunDir, RunDirError, RunId, Service};
use apex_telemetry::{Counter, Gauge, Metrics};
use apex_transport::{Link, Receiver, Sender, TransportConfig, TransportError};
use serde::{Deserialize, Serialize};
use std::cell::RefCell;
use std::rc::Rc;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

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
    /// TD3 exploration noise of actor `i` of `N`: `σ_i = base^(1 + α·i/(N−1))`, Ape-X's ladder
    /// (Horgan et al. 2018, with their ε = 0.4, α = 7); SAC samples its own policy instead.
    pub noise_base: f64,
    pub noise_alpha: f64,
    /// Batches an actor holds while its link to the replay is down (past its window of
    /// `transport.transition_queue` unacknowledged batches), before `when_spool_full` applies.
    /// A replay that is only slow is waited for instead.
    pub spool_batches: usize,
    /// With the link down and the spool full: `pause` (default: the envs wait, nothing is
    /// lost) or `drop_oldest` (the envs keep stepping; the oldest spooled batch is dropped and
    /// counted).
    pub when_spool_full: SpoolFull,
}

impl Default for ActorsConfig {
    fn default() -> Self {
        Self {
            count: 2,
            envs_per_actor: 4,
            flush_rows: 64,
            noise_base: 0.4,
            noise_alpha: 7.0,
            spool_batches: 1024,
            when_spool_full: SpoolFull::Pause,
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
            // Remote actors have ids past the local count: they take the ladder again.
            (actor % n) as f64 / (n - 1) as f64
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
    #[error("the run refused this actor: {0}")]
    Refused(String),
    #[error("stopped before the run answered")]
    Stopped,
}

impl ActorError {
    /// Whether the run refused this actor ([`TransportError::is_refusal`]), or its env is not
    /// the run's: started again unchanged, it would be refused again.
    pub fn is_refusal(&self) -> bool {
        match self {
            Self::Refused(_) | Self::Mismatch(_) => true,
            Self::Transport(e) => e.is_refusal(),
            _ => false,
        }
    }
}

/// How long a stopping actor waits for the replay to acknowledge its last batches: a replay
/// that takes them answers within milliseconds (a remote one within a round trip), and one that
/// holds them back (its rate limiter, once the learner has stopped) will not take them at all;
/// the whole run's stop has two seconds.
const SETTLE: Duration = Duration::from_millis(300);

/// How long one join question waits for the replay's answer.
const JOIN_TIMEOUT: Duration = Duration::from_secs(5);
/// How long an actor asks again while its id is held by another live process
/// ([`apex_proto::wire::IN_USE`]): twice the replay's lease, so a holder that died has let go.
const IN_USE_FOR: Duration = Duration::from_secs(10);
/// Heartbeats are this far apart: well within the replay's lease on a link.
const HEARTBEAT_EVERY: Duration = Duration::from_secs(1);

/// Who an actor process is, and how long it waits for the replay at its start.
struct Opening {
    id: u32,
    /// Restarts of this actor so far (its seed changes with them).
    incarnation: u64,
    connect_timeout: Duration,
}

/// Waiting for the run: 0.25 s doubling to 5 s.
fn patience() -> Patience {
    Patience::new(Duration::from_millis(250), Duration::from_secs(5))
}

/// Says why the actor waits for `what`.
fn waiting_for(why: &str, what: &str) {
    tracing::info!(%why, "waiting for {what}");
}

/// Why an actor waits while nothing answers it.
const NO_ANSWER: &str = "no answer to the join question (is the run started, with `--listen`?)";

/// Asks the join question `question` on `link` until the replay answers: one that times out
/// (a link that dropped, a replay still starting) is asked again, with backoff, and so is one
/// refused because another process holds this actor's id, for [`IN_USE_FOR`] (a restarted
/// actor's old process may not have timed out yet); every other refusal is final. `Ok(None)`:
/// `stop` first, or the link does not carry the question (this host's shared memory: the
/// replay takes the Hello as a control message).
fn ask_join(
    link: &Link,
    question: &[u8],
    what: &str,
    stop: &AtomicBool,
) -> Result<Option<Vec<u8>>, ActorError> {
    let mut patience = patience();
    let mut in_use_since = None;
    loop {
        let why = match link.ask(Service::Join, question, JOIN_TIMEOUT) {
            Ok(Some(reply)) => return Ok(Some(reply)),
            Err(TransportError::NotCarried { .. }) => return Ok(None),
            Err(TransportError::Refused(why)) if why.starts_with(IN_USE) => {
                let since = *in_use_since.get_or_insert_with(Instant::now);
                if since.elapsed() >= IN_USE_FOR {
                    return Err(ActorError::Refused(why));
                }
                why
            }
            Err(TransportError::Refused(why)) => return Err(ActorError::Refused(why)),
            Err(e) => return Err(e.into()),
            Ok(None) => NO_ANSWER.to_string(),
        };
        if !patience.wait(stop, || waiting_for(&why, what)) {
            return Err(ActorError::Stopped);
        }
    }
}

/// Connects to `connect` and asks to join until the replay answers, with backoff; returns
/// the link and the answer, or `Ok(None)` if `stop` is raised first.
fn join(
    connect: &[String],
    transport: &TransportConfig,
    run: &RunId,
    hello: &Hello,
    what: &str,
    stop: &AtomicBool,
) -> Result<Option<(Link, Vec<u8>)>, ActorError> {
    let mut buf = Vec::new();
    hello.encode(run.hash(), &mut buf);
    let mut patience = patience();
    // zenoh refuses to open a client session while its router is unreachable.
    let link = loop {
        match Link::remote(run, transport, connect) {
            Ok(l) => break l,
            // A certificate the run refuses stays refused: waiting would not help.
            Err(e) if e.is_refusal() => return Err(e.into()),
            Err(e) if patience.wait(stop, || waiting_for(&e.to_string(), what)) => {}
            Err(_) => return Ok(None),
        }
    };
    match ask_join(&link, &buf, what, stop) {
        Ok(Some(reply)) => Ok(Some((link, reply))),
        Ok(None) | Err(ActorError::Stopped) => Ok(None),
        Err(e) => Err(e),
    }
}

/// Joins the run `run` of another host through its zenoh endpoints `connect` as `id`: asks
/// the replay for the run's spec and config (so this host needs no copy of them), waiting
/// with backoff while nobody answers and saying what it waits for; `brings`: the spec of the
/// env this actor steps (served on this host), which a run of that env without a spec of its
/// own adopts, and any other refuses. `Ok(None)`: `stop` was raised first.
pub(crate) fn join_run(
    connect: &[String],
    transport: &TransportConfig,
    run: &RunId,
    (id, brings): (u32, Option<&apex_proto::RunSpec>),
    stop: &AtomicBool,
) -> Result<Option<(Link, RunDir)>, ActorError> {
    let ask = Hello {
        role: Role::Actor,
        id,
        pid: std::process::id(),
        spec_hash: brings.map_or(0, |s| s.hash()),
        net_hash: 0,
        stream: 0,
        spec_json: brings.map_or(String::new(), |s| {
            serde_json::to_string(s).unwrap_or_default()
        }),
        host: apex_proto::wire::hostname(),
    };
    let at = format!("run {} at {}", run.as_str(), connect.join(", "));
    let what = format!("the replay of {at}");
    let Some((link, reply)) = join(connect, transport, run, &ask, &what, stop)? else {
        return Ok(None);
    };
    let info = RunInfo::decode(&reply, run.hash())?;
    let run_dir = RunDir::from_texts(at.as_ref(), &info.config_toml, &info.spec_json)?;
    tracing::info!(env = %run_dir.spec.env_id, run = run.as_str(), "joined the run");
    Ok(Some((link, run_dir)))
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

/// An actor's account of its transitions, written to `<run-dir>/actor-<id>.json` at its end.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ActorSummary {
    pub actor: u32,
    /// Envs stepped together (for an `ext:` env, the server's).
    pub envs: usize,
    pub env_steps: u64,
    /// Made into batches for the replay (all env steps but a last partial batch).
    pub transitions_collected: u64,
    #[serde(flatten)]
    pub outbox: crate::outbox::OutboxStats,
    #[serde(flatten)]
    pub faults: apex_envs::EnvFaults,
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
                "Transitions batched for the replay (sent, or spooled until the window allows).",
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
    weights: Receiver,
    control: Rc<Sender>,
    /// The newest heartbeat sent, encoded: said again while the envs keep the actor waiting.
    last_beat: Rc<RefCell<Vec<u8>>>,
    /// The replay's word that the run is over.
    stop: Receiver,
    /// Batches on their way to the replay, until it acknowledges them.
    outbox: Outbox,
    /// This actor's hello, encoded: said again with each heartbeat until the replay
    /// acknowledges a batch (a control message to a replay that has not yet connected to this
    /// new sender is lost; the replay counts each process's hello once).
    hello: Vec<u8>,
    policy: Option<Policy>,
    version: Option<u64>,
    /// The evaluation the newest weights carry, and the last one this actor ran.
    order: Option<EvalOrder>,
    evaluated: Option<u64>,
    /// Of the networks this actor's config describes: weights for others are refused.
    net_hash: u64,
    cfg: ActorsConfig,
    /// Transitions not yet made into a batch.
    batch: TransitionBuf,
    buf: Vec<u8>,
    obs_dim: usize,
    act_dim: usize,
    steps: u64,
    last_heartbeat: Instant,
    /// Bytes of weights and stop messages received (the outbox counts the acks).
    bytes_in: u64,
    m: ActorMetrics,
    _link: Link,
}

impl ActorProcess {
    /// Connects actor `id` to the run on this host and waits (up to `connect_timeout`) for the
    /// replay, so its first batch is not lost. `incarnation` counts restarts of this actor.
    pub fn new(
        run_dir: &RunDir,
        run: &RunId,
        (id, incarnation): (u32, u64),
        metrics: &Metrics,
        connect_timeout: Duration,
        stop: &Arc<AtomicBool>,
    ) -> Result<Self, ActorError> {
        let transport: TransportConfig = run_dir.section("transport")?;
        let link = Link::new(run, &transport, &format!("apex-actor-{id}"))?;
        let at = Opening {
            id,
            incarnation,
            connect_timeout,
        };
        Self::open(run_dir, link, run, at, (metrics, stop), None)
    }

    /// Joins the run `run` of another host through its zenoh endpoints `connect` (see
    /// [`join_run`]), then connects as actor `id`. With `via_relay`, its weights come from
    /// this host's relay ([`crate::relay`]) instead of its own download. `Ok(None)`: `stop`
    /// was raised while waiting. A refusal (another protocol version, an env that differs in
    /// this build) is [`ActorError::Refused`] with the replay's reason.
    pub fn remote(
        connect: &[String],
        transport: &TransportConfig,
        run: &RunId,
        (id, env): (u32, Option<&str>),
        via_relay: bool,
        metrics: &Metrics,
        stop: &Arc<AtomicBool>,
    ) -> Result<Option<Self>, ActorError> {
        // An env served on this host is claimed first: the run may learn its spec from it.
        let served = match env {
            None => None,
            Some(env) => {
                let name = served_name(env).ok_or_else(|| {
                    ActorError::Mismatch(format!(
                        "--env takes ext:NAME (an env served on this host), not {env}"
                    ))
                })?;
                let seed = ActorsConfig::seed(0, id, 0);
                match ExtEnv::connect(name, seed, stop.clone(), metrics) {
                    Ok(envs) => Some(envs),
                    Err(EnvError::Stopped(_)) => return Ok(None),
                    Err(e) => return Err(e.into()),
                }
            }
        };
        let brings = served.as_ref().map(|e| e.spec().clone());
        let Some((link, run_dir)) = join_run(connect, transport, run, (id, brings.as_ref()), stop)?
        else {
            return Ok(None);
        };
        let link = match via_relay {
            false => link,
            true => {
                tracing::info!(
                    "weights come from this host's relay (apex-actor --relay): acting at random until it has them"
                );
                let limits = run_dir.section("transport")?;
                link.with_host_relay(run, &limits, &format!("apex-actor-{id}"))?
            }
        };
        let at = Opening {
            id,
            incarnation: 0,
            // A run that took its spec from this actor starts its replay just now.
            connect_timeout: JOIN_TIMEOUT * 6,
        };
        let served = served.map(|e| Box::new(e) as Box<dyn BatchEnv>);
        match Self::open(&run_dir, link, run, at, (metrics, stop), served) {
            Ok(actor) => Ok(Some(actor)),
            Err(ActorError::Stopped) => Ok(None),
            Err(e) => Err(e),
        }
    }

    /// The actor of `run_dir`'s run on `link`, stepping `served` (envs claimed already) or the
    /// run's own env, built here.
    fn open(
        run_dir: &RunDir,
        link: Link,
        run: &RunId,
        at: Opening,
        (metrics, stop): (&Metrics, &Arc<AtomicBool>),
        served: Option<Box<dyn BatchEnv>>,
    ) -> Result<Self, ActorError> {
        let Opening {
            id,
            incarnation,
            connect_timeout,
        } = at;
        let cfg: ActorsConfig = run_dir.section("actors")?;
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
        let served = match (served, served_name(&env_id)) {
            (Some(envs), _) => Some(envs),
            (None, Some(name)) => Some(
                Box::new(ExtEnv::connect(name, seed, stop.clone(), metrics)?) as Box<dyn BatchEnv>,
            ),
            (None, None) => None,
        };
        let envs: Box<dyn BatchEnv> = match served {
            Some(envs) => {
                // The server's env must be the one the run was started with.
                if envs.spec() != spec {
                    return Err(ActorError::Refused(format!(
                        "the env server of {env_id} serves {}; the run's env is {}",
                        serde_json::to_string(envs.spec()).unwrap_or_default(),
                        serde_json::to_string(spec).unwrap_or_default()
                    )));
                }
                envs
            }
            None => {
                let envs = VecEnv::new(cfg.envs_per_actor.max(1), seed, || make(&env_id))?;
                // This build's env must be the one the run was started with.
                if envs.spec() != spec {
                    return Err(ActorError::Mismatch(format!(
                        "this build's {env_id} is {:?}; the run's spec.json says {spec:?}",
                        envs.spec()
                    )));
                }
                Box::new(envs)
            }
        };
        // A router takes batches of at most MAX_BATCH_ROWS from other hosts.
        let most = cfg.flush_rows + envs.len() - 1;
        if most > MAX_BATCH_ROWS {
            return Err(ActorError::Refused(format!(
                "batches of up to {most} rows (actors.flush_rows {} + {} envs - 1) exceed the {MAX_BATCH_ROWS} a run takes",
                cfg.flush_rows,
                envs.len()
            )));
        }
        let net = PolicySpec {
            kind: run_cfg.algo.into(),
            obs_dim: spec.obs_dim(),
            act_dim: spec.act_dim(),
            ofenet: run_cfg.use_ofenet.then_some(run_cfg.ofenet),
            actor: run_cfg.actor,
        };
        let transitions = link.sender(Service::Transitions)?;
        let control = Rc::new(link.sender(Service::Control)?);
        let weights = link.receiver(Service::Weights)?;
        let run_stop = link.receiver(Service::Stop)?;
        let acks = link.receiver(Service::Acks)?;
        transitions.wait_for_receivers(1, connect_timeout)?;
        let transport: TransportConfig = run_dir.section("transport")?;
        // A new stream at every start: the replay then counts this process's batches from 0.
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos());
        let stream = apex_proto::fnv1a(format!("{}/{nanos}", std::process::id()).as_bytes()) as u32;
        let outbox = Outbox::new(
            (transitions, acks),
            (id, run.hash(), stream),
            transport.transition_queue,
            cfg.spool_batches,
            metrics,
        );
        let hello = Hello {
            role: Role::Actor,
            id,
            pid: std::process::id(),
            spec_hash: envs.spec().hash(),
            net_hash: net.hash(),
            stream,
            spec_json: String::new(),
            host: apex_proto::wire::hostname(),
        };
        let mut buf = Vec::new();
        hello.encode(run.hash(), &mut buf);
        // Across hosts the replay answers: a refusal reaches this actor with its reason.
        ask_join(
            &link,
            &buf,
            &format!("the replay of run {}", run.as_str()),
            stop,
        )?;
        control.send(&buf)?;
        let hello_bytes = buf.clone();
        let (obs_dim, act_dim) = (spec.obs_dim(), spec.act_dim());
        tracing::info!(
            actor = id,
            envs = envs.len(),
            ?exploration,
            "actor connected"
        );
        // While a server's envs keep this actor waiting (a robot's reset), its newest heartbeat
        // is said again, so the replay does not take its link to be down.
        let last_beat = Rc::new(RefCell::new(Vec::new()));
        let (beat, to_replay, mut said) = (last_beat.clone(), control.clone(), Instant::now());
        let mut envs = envs;
        envs.while_waiting(Box::new(move || {
            let beat = beat.borrow();
            if said.elapsed() >= HEARTBEAT_EVERY && !beat.is_empty() {
                said = Instant::now();
                if let Err(e) = to_replay.send(&beat) {
                    tracing::debug!(error = %e, "heartbeat not sent");
                }
            }
        }));
        Ok(Self {
            id,
            run: run.hash(),
            collector: Collector::new(envs, exploration, seed ^ 0xac70),
            weights,
            control,
            last_beat,
            stop: run_stop,
            outbox,
            hello: hello_bytes,
            policy: None,
            version: None,
            order: None,
            evaluated: None,
            batch: TransitionBuf::default(),
            net_hash: net.hash(),
            buf,
            obs_dim,
            act_dim,
            steps: 0,
            last_heartbeat: Instant::now() - HEARTBEAT_EVERY,
            bytes_in: 0,
            m: ActorMetrics::new(metrics),
            cfg,
            _link: link,
        })
    }

    /// What this actor did: every transition it collected was taken by the replay, dropped
    /// (counted), or is still unacknowledged.
    pub fn summary(&self) -> ActorSummary {
        ActorSummary {
            actor: self.id,
            envs: self.collector.envs().len(),
            env_steps: self.m.env_steps.get(),
            transitions_collected: self.m.sent.get(),
            outbox: self.outbox.stats(TransitionBatch::rows_in),
            faults: self.collector.envs().faults(),
        }
    }

    /// Acts until `stop` is set, then sends what it holds. A send cut short by the stop
    /// signal (the actor was waiting on a full replay queue) ends the run quietly.
    pub fn run(&mut self, stop: &AtomicBool) -> Result<(), ActorError> {
        let stopping = || stop.load(Ordering::Relaxed);
        while !stopping() {
            if self.run_over()? {
                break;
            }
            self.refresh_weights();
            let acted = match self.due_evaluation() {
                Some(order) => self.evaluate(order, stop),
                None => self.step(),
            };
            match acted {
                Err(ActorError::Transport(_) | ActorError::Env(EnvError::Stopped(_)))
                    if stopping() =>
                {
                    return Ok(());
                }
                r => r?,
            }
            if !self.make_room(stop)? {
                break;
            }
        }
        match self.flush().and_then(|_| self.settle()) {
            Err(ActorError::Transport(e)) => {
                tracing::info!(error = %e, "last batch not delivered: the replay is stopping too");
                Ok(())
            }
            r => r,
        }
    }

    /// Gives the replay a moment to take what is still on its way (it may be stopping too).
    fn settle(&mut self) -> Result<(), ActorError> {
        let until = Instant::now() + SETTLE;
        while !self.outbox.is_empty() && Instant::now() < until {
            self.pump()?;
            std::thread::sleep(Duration::from_millis(10));
        }
        if !self.outbox.is_empty() {
            tracing::info!(
                actor = self.id,
                "stopped with batches the replay did not acknowledge"
            );
        }
        Ok(())
    }

    fn pump(&mut self) -> Result<(), ActorError> {
        Ok(self.outbox.pump()?)
    }

    /// Holds the envs while the spool is full (or drops its oldest batch, as configured);
    /// returns `false` if `stop` was raised meanwhile.
    fn make_room(&mut self, stop: &AtomicBool) -> Result<bool, ActorError> {
        while self.outbox.full() {
            // A throttling replay (acks arrive) is always waited for.
            if self.outbox.silent() && self.cfg.when_spool_full == SpoolFull::DropOldest {
                self.outbox.drop_oldest(TransitionBatch::rows_in);
                continue;
            }
            if stop.load(Ordering::Relaxed) || self.run_over()? {
                return Ok(false);
            }
            std::thread::sleep(Duration::from_millis(5));
            self.pump()?;
            // Waiting is not dead: the replay keeps this actor's lease, and an evaluation the
            // learner orders (its last one, once it has stopped sampling) needs no room.
            self.heartbeat()?;
            self.refresh_weights();
            if let Some(order) = self.due_evaluation() {
                self.evaluate(order, stop)?;
            }
        }
        Ok(true)
    }

    /// Whether the replay said the run is over.
    fn run_over(&mut self) -> Result<bool, ActorError> {
        let (mut over, mut bytes) = (false, 0);
        let run = self.run;
        self.stop.drain(|b| {
            bytes += b.len() as u64;
            over |= Stop::decode(b, run).is_ok();
        })?;
        self.bytes_in += bytes;
        if over {
            tracing::info!(actor = self.id, "the run is over: stopping");
        }
        Ok(over)
    }

    /// Loads the newest weight snapshot, if one arrived; a bad one is counted and skipped.
    fn refresh_weights(&mut self) {
        // Decoded in place: the one copy out of shared memory is the one the loader keeps.
        let (run, net_hash) = (self.run, self.net_hash);
        let (mut newest, mut bytes) = (None, 0);
        let drained = self.weights.drain(|b| {
            bytes += b.len() as u64;
            newest = Some(
                WeightSnapshot::view(b, run, Some(net_hash))
                    .map(|w| (w.version, w.safetensors.to_vec(), w.eval)),
            )
        });
        self.bytes_in += bytes;
        if let Err(e) = drained {
            tracing::warn!(error = %e, "weights receive failed");
        }
        let Some(snapshot) = newest else { return };
        // A late joiner's first snapshot can race a newer one (see apex_transport::net).
        if let (Ok((v, _, _)), Some(held)) = (&snapshot, self.version)
            && *v < held
        {
            return;
        }
        let loaded = snapshot
            .map_err(|e| e.to_string())
            .and_then(|(version, bytes, order)| {
                let device = apex_nets::burn::tensor::Device::flex();
                let (policy, _) =
                    Policy::from_bytes(bytes, &device).map_err(|e: PolicyError| e.to_string())?;
                Ok((version, policy, order))
            });
        match loaded {
            Ok((version, policy, order)) => {
                self.order = order;
                if self.version.is_none() {
                    tracing::info!(
                        actor = self.id,
                        version,
                        "first weights: acting with the policy"
                    );
                }
                tracing::debug!(actor = self.id, version, "weights loaded");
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
        let got = self.collector.step(self.policy.as_ref())?;
        keep(&mut self.batch, &self.m, (self.obs_dim, self.act_dim), got);
        self.steps += 1;
        if self.batch.len() >= self.cfg.flush_rows {
            self.flush()?;
        }
        self.heartbeat()
    }

    /// The evaluation this actor is to run now: the order its newest weights carry, when the
    /// replay names this actor the evaluating one and it has not run that order yet.
    fn due_evaluation(&self) -> Option<EvalOrder> {
        self.order.filter(|o| {
            self.outbox.evaluates() && self.policy.is_some() && self.evaluated < Some(o.id)
        })
    }

    /// Runs `order`'s episodes with the greedy policy of the weights held, keeping its link
    /// alive meanwhile, and reports their returns to the learner (through the replay).
    fn evaluate(&mut self, order: EvalOrder, stop: &AtomicBool) -> Result<(), ActorError> {
        let (Some(policy), Some(version)) = (self.policy.clone(), self.version) else {
            return Ok(());
        };
        // A half's step under way is collection's: kept before the envs start anew.
        if let Some(got) = self.collector.settle()? {
            keep(&mut self.batch, &self.m, (self.obs_dim, self.act_dim), got);
        }
        self.flush()?;
        tracing::debug!(actor = self.id, id = order.id, version, "evaluating");
        let started = Instant::now();
        self.collector.begin_evaluation(order.seed)?;
        let mut done = Evaluation::default();
        while done.returns.len() < order.episodes as usize {
            if stop.load(Ordering::Relaxed) || self.run_over()? {
                return Ok(());
            }
            self.collector.evaluation_step(&policy, &mut done)?;
            self.pump()?;
            self.heartbeat()?;
        }
        self.collector.end_evaluation()?;
        self.evaluated = Some(order.id);
        let n = order.episodes as usize;
        let report = EvalReport {
            actor: self.id,
            id: order.id,
            version,
            returns: done.returns[..n].to_vec(),
            lengths: done.lengths[..n].iter().map(|&l| l as u32).collect(),
        };
        let mean = report.returns.iter().sum::<f64>() / n as f64;
        tracing::info!(
            actor = self.id,
            id = order.id,
            version,
            episodes = n,
            mean_return = format!("{mean:.1}"),
            took_s = format!("{:.1}", started.elapsed().as_secs_f64()),
            "evaluated"
        );
        report.encode(self.run, &mut self.buf)?;
        self.control.send(&self.buf)?;
        Ok(())
    }

    /// Says how this actor and its link are, once every [`HEARTBEAT_EVERY`]; and hello again
    /// until the replay acknowledges this actor, and while it is silent: a restarted replay
    /// knows an actor it has taken no batch from only by its hello, and acknowledges it from
    /// then on (else the actor spools as if the link were down).
    fn heartbeat(&mut self) -> Result<(), ActorError> {
        if self.last_heartbeat.elapsed() < HEARTBEAT_EVERY {
            return Ok(());
        }
        self.last_heartbeat = Instant::now();
        let link = self.outbox.link();
        let hb = Heartbeat {
            actor: self.id,
            seq: self.steps,
            env_steps: self.m.env_steps.get(),
            weight_version: self.version.unwrap_or(0),
            sent_us: self.outbox.clock_us(),
            rtt_us: link.rtt.map_or(0, |d| d.as_micros() as u64),
            bytes_in: self.bytes_in + link.bytes_in,
            spooled: link.spooled.min(u32::MAX as u64) as u32,
            reconnects: link.reconnects.min(u32::MAX as u64) as u32,
        };
        hb.encode(self.run, &mut self.buf);
        self.control.send(&self.buf)?;
        self.last_beat.borrow_mut().clone_from(&self.buf);
        if !self.outbox.acknowledged() || self.outbox.silent() {
            self.control.send(&self.hello)?;
        }
        Ok(())
    }

    /// Sends the buffered transitions as one batch (waits while the replay's queue is full).
    fn flush(&mut self) -> Result<(), ActorError> {
        if self.batch.is_empty() {
            return Ok(());
        }
        let mut encoded = Vec::new();
        TransitionBatch {
            actor: self.id,
            stream: self.outbox.stream(),
            // Numbered when it leaves the outbox.
            seq: 0,
            rows: self.batch.rows(),
            priority: None,
        }
        .encode(self.run, self.obs_dim, self.act_dim, &mut encoded)?;
        self.outbox.push(encoded);
        self.m.sent.inc(self.batch.len() as u64);
        self.m.batches.inc(1);
        self.batch.clear();
        self.pump()
    }
}

/// The transitions of a step, into the batch to send: the rows of envs that failed are no
/// transitions, the runs between them are.
fn keep(
    batch: &mut TransitionBuf,
    m: &ActorMetrics,
    (obs_dim, act_dim): (usize, usize),
    got: Collected<'_>,
) {
    let (t, n) = (&got.transitions, got.transitions.len());
    let mut from = 0;
    for to in got.failed.iter().copied().chain([n]) {
        if to > from {
            batch.extend(&t.slice(from, to, obs_dim, act_dim));
        }
        from = to + 1;
    }
    for &(_, ret, _) in got.finished {
        m.episode_return.set(ret);
    }
    m.episodes.inc(got.finished.len() as u64);
    m.env_steps.inc(n as u64);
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
