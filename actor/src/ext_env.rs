//! `ext:NAME`: the envs of a server on this host (`apexrl.serve(make_env, num_envs=N,
//! name=NAME)` in Python), stepped by this actor as one batch over
//! [`apex_proto::env_protocol`]. The server decides how many envs there are.
//!
//! An env whose step failed (it raised, or returned NaN or a wrong shape) makes no
//! transition: it is counted, its row left out, and the server has started it anew. A robot
//! may take its time: the actor waits for an answer on an event, without spinning, and says
//! every 10 s what it waits for (and in `apex_actor_env_wait_seconds`). When the server is
//! gone, the actor keeps what it has collected, waits for a server of the same name, and goes
//! on with new episodes there; one that serves another env is refused.
//!
//! A server that steps a part of its envs (`partial_steps`, every `apexrl` server but one of a
//! `gymnasium.vector` env) is stepped in two halves ([`HalfSteps`]): the server steps one
//! half while the actor computes the other's actions, so it never waits for the actor.

use crate::patience::{Patience, pause};
use apex_envs::{BatchEnv, EnvError, EnvFaults, HalfSteps, VecStep};
use apex_proto::RunSpec;
use apex_proto::env_protocol::{
    self as ep, Dims, Kind, Observations, Reset, ServedSpec, Status, Step, Stepped,
};
use apex_telemetry::{Counter, Gauge, Metrics};
use apex_transport::env_port::{Claim, EnvPort, Pending, env_servers};
use std::ops::Range;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// The prefix of an env id that names a served env.
pub const PREFIX: &str = "ext:";

/// The name in `ext:NAME`, if `env_id` is one.
pub fn served_name(env_id: &str) -> Option<&str> {
    env_id.strip_prefix(PREFIX).filter(|n| !n.is_empty())
}

/// How often a waiting actor looks at its server (and at a stop).
const TICK: Duration = Duration::from_millis(250);
/// How often it says what it waits for.
const SAY_EVERY: Duration = Duration::from_secs(10);

struct ExtMetrics {
    failures: Counter,
    safety_stops: Counter,
    servers_lost: Counter,
    waiting: Gauge,
}

impl ExtMetrics {
    fn new(m: &Metrics) -> Self {
        Self {
            failures: m.counter(
                "apex_actor_env_failures_total",
                "Env steps that failed on the env server (raised, NaN, wrong shape): no transition, the episode ended.",
                &[],
            ),
            safety_stops: m.counter(
                "apex_actor_env_safety_stops_total",
                "Episodes the env ended for safety (info[\"safety_stop\"]).",
                &[],
            ),
            servers_lost: m.counter(
                "apex_actor_env_servers_lost_total",
                "Times the env server went away and the actor waited for another.",
                &[],
            ),
            waiting: m.gauge(
                "apex_actor_env_wait_seconds",
                "Seconds the actor has waited for the env server's current answer (0: not waiting).",
                &[],
            ),
        }
    }
}

/// The envs of one claimed server.
pub struct ExtEnv {
    name: String,
    port: EnvPort,
    spec: ServedSpec,
    run_spec: RunSpec,
    dims: Dims,
    seq: u64,
    /// Counts the starts of every env ([`ExtEnv::start`]): a half's step begun before the
    /// latest is void.
    generation: u64,
    /// The halves' steps under way.
    flights: [Option<Flight>; 2],
    buf: Vec<u8>,
    obs: Vec<f32>,
    step: VecStep,
    returns: Vec<f64>,
    lengths: Vec<usize>,
    stop: Arc<AtomicBool>,
    /// Called at every tick of a wait ([`BatchEnv::while_waiting`]).
    hook: Option<Box<dyn FnMut()>>,
    m: ExtMetrics,
}

/// A half's step under way: its question's number, the envs' generation it was begun in,
/// and its answer to come (`None`: the question could not be sent, the server is gone).
struct Flight {
    seq: u64,
    generation: u64,
    pending: Option<Pending>,
}

/// Why no answer came.
enum Lost {
    /// The server's process is gone.
    Server,
    Stopped,
}

impl ExtEnv {
    /// Claims a server of `ext:name` on this host, waiting (and saying so) until one is free,
    /// asks its spec and starts its envs, env `i` seeded with `seed + i`.
    pub fn connect(
        name: &str,
        seed: u64,
        stop: Arc<AtomicBool>,
        metrics: &Metrics,
    ) -> Result<Self, EnvError> {
        let (port, spec) = claim(name, &stop)?;
        tracing::info!(
            env = %format!("{PREFIX}{name}"),
            server = port.id(),
            serves = %spec.description,
            envs = spec.num_envs,
            "env server claimed"
        );
        let mut env = Self::with(name, port, spec, stop, metrics);
        env.start(Some(seed))?;
        Ok(env)
    }

    fn with(
        name: &str,
        port: EnvPort,
        spec: ServedSpec,
        stop: Arc<AtomicBool>,
        metrics: &Metrics,
    ) -> Self {
        let dims = Dims::from(&spec);
        let (n, d) = (dims.envs, dims.obs);
        Self {
            name: name.to_string(),
            run_spec: spec.run_spec(&format!("{PREFIX}{name}")),
            port,
            spec,
            dims,
            seq: 0,
            generation: 0,
            flights: [None, None],
            buf: Vec::new(),
            obs: vec![0.0; n * d],
            step: VecStep::zeros(n, d),
            returns: vec![0.0; n],
            lengths: vec![0; n],
            stop,
            hook: None,
            m: ExtMetrics::new(metrics),
        }
    }

    /// What the server serves.
    pub fn served(&self) -> &ServedSpec {
        &self.spec
    }

    fn env(&self) -> String {
        format!("{PREFIX}{}", self.name)
    }

    /// Asks `question` (in `self.buf`), waiting as long as the server lives.
    fn ask(&mut self, what: &str) -> Result<Vec<u8>, Lost> {
        match self.port.send(&self.buf) {
            Ok(pending) => self.wait_for(&pending, what),
            Err(e) => Err(self.link_failed(e)),
        }
    }

    /// Waits for the answer to `pending` as long as the server lives, saying so now and then.
    fn wait_for(&mut self, pending: &Pending, what: &str) -> Result<Vec<u8>, Lost> {
        let (pid, stop, waiting) = (self.spec.pid, self.stop.clone(), &self.m.waiting);
        let (env, server) = (self.env(), self.port.id().to_string());
        let mut said = Instant::now();
        let hook = &mut self.hook;
        let answer = self.port.wait(pending, TICK, |waited| {
            if waited >= TICK {
                waiting.set(waited.as_secs_f64());
                if let Some(h) = hook.as_mut() {
                    h();
                }
            }
            if waited >= SAY_EVERY && said.elapsed() >= SAY_EVERY {
                said = Instant::now();
                tracing::info!(%env, server, waited_s = waited.as_secs(), "waiting for the env server to answer its {what}");
            }
            !stop.load(Ordering::Relaxed) && alive(pid)
        });
        waiting.set(0.0);
        match answer {
            Ok(Some(a)) => Ok(a),
            Ok(None) if self.stop.load(Ordering::Relaxed) => Err(Lost::Stopped),
            Ok(None) => Err(Lost::Server),
            Err(e) => Err(self.link_failed(e)),
        }
    }

    fn link_failed(&self, e: impl std::fmt::Display) -> Lost {
        tracing::warn!(env = %self.env(), error = %e, "the env server's link failed");
        Lost::Server
    }

    /// Starts every env (`Reset`), taking another server of the name while this one is lost.
    fn start(&mut self, seed: Option<u64>) -> Result<(), EnvError> {
        self.generation += 1;
        loop {
            self.seq += 1;
            Reset { seed }.encode(self.seq, &mut self.buf);
            match self.ask("reset") {
                Ok(a) => match self.answer(&a, Kind::Observations, self.seq)? {
                    true => {
                        let (_, o) =
                            Observations::decode(&a, &self.dims).map_err(|e| self.bad(e))?;
                        self.obs = o.obs;
                        self.returns.iter_mut().for_each(|r| *r = 0.0);
                        self.lengths.iter_mut().for_each(|l| *l = 0);
                        return Ok(());
                    }
                    // The reset raised: said, and asked again after a pause.
                    false => pause(&self.stop, Duration::from_secs(1)),
                },
                Err(Lost::Stopped) => return Err(EnvError::Stopped(self.env())),
                Err(Lost::Server) => self.reconnect()?,
            }
        }
    }

    /// Checks that `a` answers question `asked` with `want`: `Ok(false)` for a
    /// [`Kind::Failure`] (logged).
    fn answer(&self, a: &[u8], want: Kind, asked: u64) -> Result<bool, EnvError> {
        match ep::peek(a).map_err(|e| self.bad(e))? {
            (kind, seq) if kind == want && seq == asked => Ok(true),
            (Kind::Failure, _) => {
                let (_, why) = ep::decode_failure(a).map_err(|e| self.bad(e))?;
                tracing::warn!(env = %self.env(), server = self.port.id(), "the env server could not answer: {why}");
                Ok(false)
            }
            (kind, seq) => Err(self.bad(format!(
                "answered question {seq} with {kind:?}; {want:?} to question {asked} was due"
            ))),
        }
    }

    fn bad(&self, why: impl std::fmt::Display) -> EnvError {
        EnvError::Served {
            env: format!("{}/{}", self.env(), self.port.id()),
            reason: why.to_string(),
        }
    }

    /// The server is gone: waits for another of the name, which must serve the same env.
    fn reconnect(&mut self) -> Result<(), EnvError> {
        self.m.servers_lost.inc(1);
        tracing::warn!(env = %self.env(), server = self.port.id(), "the env server is gone: what was collected is kept; waiting for a server of the name");
        let (port, spec) = claim(&self.name, &self.stop)?;
        let same = ServedSpec {
            pid: self.spec.pid,
            description: self.spec.description.clone(),
            ..spec.clone()
        };
        if same != self.spec {
            return Err(EnvError::Served {
                env: format!("{}/{}", self.env(), port.id()),
                reason: format!(
                    "the new server serves another env: {} where the run's was {}",
                    spec.to_json(),
                    self.spec.to_json()
                ),
            });
        }
        tracing::info!(env = %self.env(), server = port.id(), "env server claimed again: new episodes");
        (self.port, self.spec) = (port, spec);
        Ok(())
    }

    /// Takes an answer to a step of `rows` into their rows of the batch's columns.
    fn take(&mut self, s: Stepped, rows: Range<usize>) -> Result<(), EnvError> {
        if s.first != rows.start || s.reward.len() != rows.len() {
            return Err(self.bad(format!(
                "answered a step of envs {}..{} with envs {}..{}",
                rows.start,
                rows.end,
                s.first,
                s.first + s.reward.len()
            )));
        }
        for f in &s.failures {
            self.m.failures.inc(1);
            tracing::warn!(env = %self.env(), server = self.port.id(), index = f.env, step = f.step, "env {} failed at step {} of its episode: {}; the episode is over", f.env, f.step, f.message);
        }
        let (d, step) = (self.dims.obs, &mut self.step);
        let cells = rows.start * d..rows.end * d;
        self.obs[cells.clone()].copy_from_slice(&s.obs);
        step.next_obs[cells].copy_from_slice(&s.next_obs);
        step.reward[rows.clone()].copy_from_slice(&s.reward);
        step.terminated[rows.clone()].copy_from_slice(&s.terminated);
        step.truncated[rows.clone()].copy_from_slice(&s.truncated);
        step.finished.clear();
        step.failed.clear();
        for (i, status) in rows.zip(&s.status) {
            if *status == Status::Failed {
                step.failed.push(i);
                self.returns[i] = 0.0;
                self.lengths[i] = 0;
                continue;
            }
            if *status == Status::SafetyStop {
                self.m.safety_stops.inc(1);
            }
            self.returns[i] += step.reward[i] as f64;
            self.lengths[i] += 1;
            if step.terminated[i] == 1 || step.truncated[i] == 1 {
                step.finished.push((i, self.returns[i], self.lengths[i]));
                self.returns[i] = 0.0;
                self.lengths[i] = 0;
            }
        }
        Ok(())
    }

    /// The step of `rows` made no transition: the server was lost mid-step, or could not
    /// answer, and every env was started anew.
    fn none_stepped(&mut self, rows: Range<usize>) {
        self.step.finished.clear();
        self.step.failed = rows.collect();
    }

    /// Takes the answer to the step of `rows` (question `asked`), starting every env anew
    /// when there is none.
    fn stepped(
        &mut self,
        answer: Result<Vec<u8>, Lost>,
        asked: u64,
        rows: Range<usize>,
    ) -> Result<(), EnvError> {
        match answer {
            Ok(a) => match self.answer(&a, Kind::Stepped, asked)? {
                true => {
                    let (_, s) = Stepped::decode(&a, &self.dims).map_err(|e| self.bad(e))?;
                    return self.take(s, rows);
                }
                false => self.start(None)?,
            },
            Err(Lost::Stopped) => return Err(EnvError::Stopped(self.env())),
            Err(Lost::Server) => {
                self.reconnect()?;
                self.start(None)?;
            }
        }
        self.none_stepped(rows);
        Ok(())
    }
}

impl BatchEnv for ExtEnv {
    fn len(&self) -> usize {
        self.dims.envs
    }

    fn spec(&self) -> &RunSpec {
        &self.run_spec
    }

    fn obs(&self) -> &[f32] {
        &self.obs
    }

    fn step(&mut self, actions: &[f32]) -> Result<&VecStep, EnvError> {
        self.seq += 1;
        Step::encode(self.seq, 0, actions, &self.dims, &mut self.buf).map_err(|e| self.bad(e))?;
        let answer = self.ask("step");
        self.stepped(answer, self.seq, 0..self.dims.envs)?;
        Ok(&self.step)
    }

    fn last(&self) -> &VecStep {
        &self.step
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<(), EnvError> {
        self.start(seed)
    }

    fn while_waiting(&mut self, hook: Box<dyn FnMut()>) {
        self.hook = Some(hook);
    }

    fn faults(&self) -> EnvFaults {
        EnvFaults {
            env_failures: self.m.failures.get(),
            safety_stops: self.m.safety_stops.get(),
            servers_lost: self.m.servers_lost.get(),
        }
    }

    fn halves(&mut self) -> Option<&mut dyn HalfSteps> {
        let split = self.spec.partial_steps && self.dims.envs >= 2;
        split.then_some(self as &mut dyn HalfSteps)
    }
}

impl HalfSteps for ExtEnv {
    fn half(&self, h: usize) -> Range<usize> {
        let (n, mid) = (self.dims.envs, self.dims.envs / 2);
        if h == 0 { 0..mid } else { mid..n }
    }

    fn under_way(&self, h: usize) -> bool {
        self.flights[h].is_some()
    }

    fn begin(&mut self, h: usize, actions: &[f32]) -> Result<(), EnvError> {
        self.seq += 1;
        let first = self.half(h).start;
        Step::encode(self.seq, first, actions, &self.dims, &mut self.buf)
            .map_err(|e| self.bad(e))?;
        // A question that could not be sent is the lost server's, found at its end.
        let pending = self
            .port
            .send(&self.buf)
            .map_err(|e| self.link_failed(e))
            .ok();
        self.flights[h] = Some(Flight {
            seq: self.seq,
            generation: self.generation,
            pending,
        });
        Ok(())
    }

    fn end(&mut self, h: usize) -> Result<&VecStep, EnvError> {
        let rows = self.half(h);
        let Some(flight) = self.flights[h].take() else {
            return Err(self.bad(format!("no step of half {h} is under way")));
        };
        if flight.generation != self.generation {
            // Begun before every env was started anew (the other half's server was lost).
            self.none_stepped(rows);
            return Ok(&self.step);
        }
        let answer = match &flight.pending {
            Some(p) => self.wait_for(p, "step"),
            None => Err(Lost::Server),
        };
        self.stepped(answer, flight.seq, rows)?;
        Ok(&self.step)
    }
}

/// What a server of `ext:name` on this host serves, and how many servers of the name there
/// are: for a run that starts on it (waits, and says so, until one is up).
pub fn probe(name: &str, stop: &Arc<AtomicBool>) -> Result<(ServedSpec, usize), EnvError> {
    let (port, spec) = claim(name, stop)?;
    drop(port);
    let servers = env_servers(name)
        .map_err(|e| EnvError::Served {
            env: format!("{PREFIX}{name}"),
            reason: e.to_string(),
        })?
        .len();
    Ok((spec, servers.max(1)))
}

/// Whether process `pid` lives (on this host, where the server runs).
fn alive(pid: u32) -> bool {
    std::path::Path::new(&format!("/proc/{pid}")).exists()
}

/// Claims a free server of `name` that answers with its spec, waiting for one with backoff
/// and saying so.
fn claim(name: &str, stop: &Arc<AtomicBool>) -> Result<(EnvPort, ServedSpec), EnvError> {
    loop {
        let port = claim_any(name, stop)?;
        if let Some(spec) = ask_spec(name, &port, stop)? {
            return Ok((port, spec));
        }
    }
}

/// Claims the first free server of `name`.
fn claim_any(name: &str, stop: &AtomicBool) -> Result<EnvPort, EnvError> {
    let env = format!("{PREFIX}{name}");
    let mut patience = Patience::new(Duration::from_millis(50), Duration::from_secs(1));
    loop {
        let ids = env_servers(name).map_err(|e| EnvError::Served {
            env: env.clone(),
            reason: e.to_string(),
        })?;
        let mut taken = 0;
        // A server's id starts with its pid: one that died stays listed until iceoryx2
        // cleans up after it, and is never claimed.
        let live = |id: &&String| {
            let pid = id.split('-').next().and_then(|p| p.parse().ok());
            pid.is_none_or(alive)
        };
        for id in ids.iter().filter(live) {
            match EnvPort::claim(name, id) {
                Ok(port) => return Ok(port),
                Err(Claim::Taken) => taken += 1,
                Err(Claim::Gone) => {}
                Err(Claim::Failed(e)) => {
                    tracing::debug!(%env, server = id, error = %e, "env server not claimed")
                }
            }
        }
        let servers = ids.len();
        let say = || tracing::info!(%env, servers, taken, "waiting for a free env server of {name} on this host (start one with apexrl.serve(make_env, name={name:?}))");
        if stop.load(Ordering::Relaxed) || !patience.wait(stop, say) {
            return Err(EnvError::Stopped(env));
        }
    }
}

/// A server answers its spec at once; one that does not within this long is dead or stuck.
const SPEC_WITHIN: Duration = Duration::from_secs(10);

/// The spec of a claimed server; `None` when it does not answer within [`SPEC_WITHIN`].
fn ask_spec(
    name: &str,
    port: &EnvPort,
    stop: &Arc<AtomicBool>,
) -> Result<Option<ServedSpec>, EnvError> {
    let env = format!("{PREFIX}{name}/{}", port.id());
    let mut buf = Vec::new();
    ep::encode_spec_request(0, &mut buf);
    let stopped = stop.clone();
    let answer = port
        .ask(&buf, TICK, |waited| {
            !stopped.load(Ordering::Relaxed) && waited < SPEC_WITHIN
        })
        .map_err(|e| EnvError::Served {
            env: env.clone(),
            reason: e.to_string(),
        })?;
    if stop.load(Ordering::Relaxed) {
        return Err(EnvError::Stopped(env));
    }
    let Some(answer) = answer else {
        tracing::warn!(%env, "the env server did not answer its spec: taking another");
        return Ok(None);
    };
    let (_, spec) = ep::decode_spec(&answer).map_err(|e| EnvError::Served {
        env,
        reason: e.to_string(),
    })?;
    Ok(Some(spec))
}
