//! The replay server of the distributed mode: takes transition batches from many actors,
//! serves prioritized minibatches to one learner and applies its priority updates, all over
//! the run's shared-memory services ([`apex_transport`]).
//!
//! One thread, woken by the senders' notifications (never busy-polling): each wake-up ingests
//! queued transition batches while the rate limiter allows inserts (otherwise the batches stay
//! queued and the actors wait: back-pressure, not loss), applies priority updates, records
//! actor heartbeats, then answers sample requests while the limiter allows sampling. Every
//! message is decoded and validated first; a bad one is counted under its reason and dropped,
//! and the server carries on. An actor whose hello names another env spec is refused, and its
//! transitions with it, until it says hello with the run's spec.
//!
//! Every batch taken is also handed to the segment writer ([`crate::segments`]), so a server
//! started again with `resume` (after a crash too) comes back with its data and each actor's
//! place in its stream; what the crash took is counted, and the actors send again what they
//! still hold.

use crate::links::Links;
use crate::segments::{
    self, PersistConfig, PersistStats, RecoveryReport, SegmentError, SegmentMeta,
};
use crate::{
    PrioritizedBatch, PrioritizedConfig, PrioritizedReplay, RateLimiter, RateLimiterConfig,
    ReplayError,
};
use apex_proto::wire::{
    Ack, EvalReport, Expect, Heartbeat, Hello, Kind, MAX_BATCH_ROWS, PriorityUpdate, ReplayStatus,
    Role, SampleReplyRef, SampleRequest, Stop, TransitionBatch, WireError,
};
use apex_proto::{Draw, RunDir, RunId, Service};
use apex_telemetry::{Counter, Gauge, Metrics};
use apex_transport::{
    Link, Origin, Receiver, Relay, Sender, Served, TransportConfig, TransportError, Wake,
};
use rand::SeedableRng;
use rand::rngs::StdRng;
use serde::{Deserialize, Serialize};
use std::collections::{HashMap, HashSet, VecDeque};
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// How often a stream that did not move is acknowledged anyway.
const ACK_EVERY: Duration = Duration::from_secs(1);
/// How often the replay's status is sent while it takes nothing.
const STATUS_IDLE_EVERY: Duration = Duration::from_secs(1);

/// The replay server's part of the run config (`[prioritized]`, `[rate_limiter]`,
/// `[persistence]`, `[transport]` of `config.toml`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServerConfig {
    pub prioritized: PrioritizedConfig,
    pub rate_limiter: RateLimiterConfig,
    pub persistence: PersistConfig,
    pub transport: TransportConfig,
}

#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    #[error(transparent)]
    Transport(#[from] TransportError),
    #[error(transparent)]
    Replay(#[from] ReplayError),
    #[error(transparent)]
    Segments(#[from] SegmentError),
    #[error(
        "{0} holds the segments of an earlier replay: continue that run with `apex train --resume`, or remove them"
    )]
    Leftover(String),
}

/// What the server has done, written to `<run-dir>/replay-stats.json` when it stops.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ServerStats {
    pub batches_received: u64,
    pub transitions_received: u64,
    /// Messages refused on any service (the metrics break them down by reason).
    pub rejected: u64,
    /// Transitions evicted at capacity.
    pub evicted: u64,
    /// Transitions held now.
    pub size: u64,
    pub sampled_batches: u64,
    pub priority_updates: u64,
    pub stale_priorities: u64,
    pub actor_hellos: u64,
    /// Batches dropped because they came again (re-sent after a lost ack), or after a gap in
    /// their stream (re-sent later); over all actors.
    pub stream_duplicates: u64,
    pub stream_gaps: u64,
    /// Batches from other hosts dropped at a full queue (re-sent by their actors).
    pub remote_overflowed: u64,
    /// Messages of other hosts' processes that access control refused.
    pub acl_denied: u64,
    /// Messages of other hosts' actor ids that no process held yet (before their hello).
    pub unclaimed: u64,
    /// Weight snapshots sent to other hosts: one per remote actor, or per host relay (for all
    /// of its host's actors), per version it got.
    pub weights_answers: u64,
    /// Transitions the replay held (all of the actors' warm-up) when the learner asked for its
    /// first update batch; `None` before.
    pub trained_from: Option<u64>,
    /// What the segment writer did (`None`: persistence off).
    pub persistence: Option<PersistStats>,
    /// What this replay recovered from the segments at start (`None`: it started empty).
    pub recovery: Option<RecoveryReport>,
    /// Batches actors had sent to the replay before it restarted that its segments lacked (its
    /// last flush interval): acknowledged then, so never sent again.
    pub lost_at_restart: u64,
}

/// The run's end is told this many times, this far apart.
const STOP_REPEATS: usize = 5;
const STOP_EVERY: Duration = Duration::from_millis(100);

/// Sample requests queued at most; more are refused (counted as `out_of_range`).
const MAX_PENDING: usize = 1024;

/// Longest sleep between two looks at the queues when nobody notifies.
const IDLE_WAIT: Duration = Duration::from_millis(20);

struct Io {
    transitions: Receiver,
    priorities: Receiver,
    requests: Receiver,
    control: Receiver,
    replies: Sender,
    /// Tells the learner this replay's incarnation and how many transitions it has taken.
    status: Sender,
    /// Tells the actors the run is over (those of other hosts have no other way to know).
    stop: Sender,
    /// Tells each actor how far its stream is taken.
    acks: Sender,
    /// Tells the run's output of actors joining and of their links.
    actors: Sender,
    /// Passes the actors' evaluation reports to the learner.
    eval_reports: Sender,
    wake: Wake,
    /// Answers remote actors' join questions while the run listens for them.
    _join: Option<Served>,
    /// The learner's newest weights, for remote actors to pull.
    weights: Option<Relay>,
    // Keeps the node (and its services) alive as long as the ports.
    _link: Link,
}

struct ServerMetrics {
    batches: Counter,
    transitions: Counter,
    evicted: Counter,
    size: Gauge,
    sampled: Counter,
    samples_per_insert: Gauge,
    priority_updates: Counter,
    stale_priorities: Counter,
    actors: Counter,
    overflowed: Counter,
    denied: Counter,
    unclaimed: Counter,
    weights_answers: Counter,
    /// `rejected_total{service, reason}`, created on first use.
    rejected: HashMap<(&'static str, &'static str), Counter>,
    metrics: Metrics,
}

impl ServerMetrics {
    fn new(metrics: &Metrics) -> Self {
        let m = metrics;
        Self {
            batches: m.counter("apex_replay_batches_received_total", "Transition batches accepted.", &[]),
            transitions: m.counter("apex_replay_transitions_received_total", "Transitions accepted into the replay.", &[]),
            evicted: m.counter("apex_replay_transitions_dropped_total", "Transitions evicted (FIFO) at capacity; none are lost in transport: actors wait for acknowledgements and re-send what was not taken.", &[]),
            overflowed: m.counter("apex_replay_remote_batches_overflowed_total", "Batches from other hosts dropped on arrival because the queue was full (an actor past its window); their actors re-send them.", &[]),
            unclaimed: m.counter("apex_replay_unclaimed_total", "Messages of another host's actor id that no process holds yet (a restarted replay before the actor's hello, or made-up ids): dropped; an actor sends its batches again once its hello is taken.", &[]),
            denied: m.counter("apex_replay_acl_denied_total", "Messages and declarations of other hosts' processes refused by access control (publishing weights, reading transitions, anything but an actor's part); each kind is logged once with the peer's identity.", &[]),
            weights_answers: m.counter("apex_replay_weights_answers_total", "Weight snapshots sent to other hosts: one per remote actor, or per host relay (for all of its host's actors), per version it got.", &[]),
            size: m.gauge("apex_replay_size", "Transitions held.", &[]),
            sampled: m.counter("apex_replay_sampled_batches_total", "Minibatches sent to the learner.", &[]),
            samples_per_insert: m.gauge("apex_replay_samples_per_insert", "Sampled transitions per inserted transition (after min_size).", &[]),
            priority_updates: m.counter("apex_replay_priority_updates_total", "Priorities applied.", &[]),
            stale_priorities: m.counter("apex_replay_stale_priorities_total", "Priority updates ignored: their transition was evicted since it was sampled.", &[]),
            actors: m.counter("apex_replay_actor_hellos_total", "Actor processes that said hello (restarts count again).", &[]),
            rejected: HashMap::new(),
            metrics: m.clone(),
        }
    }

    fn rejected(&mut self, service: Service, reason: &'static str) -> &Counter {
        let metrics = &self.metrics;
        self.rejected
            .entry((service.name(), reason))
            .or_insert_with(|| {
                metrics.counter(
                    "apex_replay_rejected_total",
                    "Messages refused, by service and reason; nothing of a refused message is kept.",
                    &[("service", service.name()), ("reason", reason)],
                )
            })
    }
}

struct State {
    replay: PrioritizedReplay,
    limiter: RateLimiter,
    expect: Expect,
    spec_hash: u64,
    /// Actors whose hello was refused: their transitions are dropped too.
    refused: HashSet<u32>,
    /// Which process holds which actor id (shared with the join question's answers).
    identities: crate::identity::Shared,
    /// The (actor, pid) of every accepted hello: a process is counted once.
    hellos: HashSet<(u32, u32)>,
    /// Each actor's stream of batches, as far as it is taken.
    streams: HashMap<u32, Stream>,
    /// Remote batches dropped on arrival so far (a full queue), access-control refusals and
    /// weights answers, as the transport counts them.
    overflowed: u64,
    denied: u64,
    weights_answers: u64,
    rng: StdRng,
    pending: VecDeque<SampleRequest>,
    sample: PrioritizedBatch,
    buf: Vec<u8>,
    /// Each actor's link as its heartbeats tell it, and the learner's step clock.
    links: Links,
    rejected: u64,
    /// Started with `--resume`: actors may have streams older than this replay.
    restarted: bool,
    /// Drawn at start: the learner tells a restarted replay by it.
    incarnation: u64,
    /// When the newest status was sent, and the count it carried.
    status_sent: Option<(Instant, u64)>,
    persist: Option<segments::Persist>,
    recovery: Option<RecoveryReport>,
    lost_at_restart: Counter,
    /// Evaluation reports taken from actors, to pass to the learner.
    eval_reports: Vec<Vec<u8>>,
    m: ServerMetrics,
}

pub struct Server {
    io: Io,
    state: State,
}

impl Server {
    /// Opens the run's services for the replay role; with `resume`, the replay is rebuilt from
    /// the segments in `<run-dir>/replay/` first. Receivers exist before this returns, so a
    /// sender that waits for its receiver loses nothing afterwards.
    pub fn new(
        run: &RunId,
        cfg: &ServerConfig,
        run_dir: &RunDir,
        seed: u64,
        metrics: &Metrics,
        resume: bool,
    ) -> Result<Self, ServerError> {
        let spec = &run_dir.spec;
        let (obs_dim, act_dim) = (spec.obs_dim(), spec.act_dim());
        let dir = run_dir.path.join(segments::DIR);
        let meta = SegmentMeta {
            obs_dim,
            act_dim,
            env: spec.env_id.clone(),
            spec_hash: spec.hash(),
        };
        if !resume && segments::exists(&dir) {
            return Err(ServerError::Leftover(dir.display().to_string()));
        }
        let recovered = match resume {
            true => segments::recover(&dir, &cfg.prioritized, &meta)?,
            false => None,
        };
        if let Some(r) = &recovered {
            report_recovery(&r.report, &dir);
        } else if resume {
            tracing::warn!(dir = %dir.display(), "no replay segments to resume from: starting empty");
        }
        let persist = match cfg.persistence.enabled {
            true => Some(segments::Persist::start(
                &dir,
                &cfg.persistence,
                &cfg.prioritized,
                meta,
                recovered.as_ref(),
                metrics,
            )?),
            false => None,
        };
        let lost_at_restart = metrics.counter(
            "apex_replay_lost_at_restart_total",
            "Batches actors sent before the replay restarted that its segments lacked (the last flush interval before the crash).",
            &[],
        );
        let (replay, streams, recovery) = match recovered {
            Some(r) => (r.replay, r.streams, Some(r.report)),
            None => {
                let r = PrioritizedReplay::new(cfg.prioritized.clone(), obs_dim, act_dim)?;
                (r, Vec::new(), None)
            }
        };
        let mut limiter = RateLimiter::new(cfg.rate_limiter.clone())?;
        // A resumed replay continues on its target ratio, not from an empty history.
        limiter.resume_at(replay.inserted());
        let mut transport = cfg.transport.clone();
        transport.largest_message = Some(crate::join::LARGEST_QUESTION.max(
            TransitionBatch::encoded_len(MAX_BATCH_ROWS, obs_dim, act_dim),
        ));
        let link = Link::for_role(run, &transport, Role::Replay, "apex-replay")?;
        let refusals = metrics.counter(
            "apex_replay_joins_refused_total",
            "Actors of other hosts refused at their join question (another protocol version, env or networks).",
            &[],
        );
        let identities = crate::identity::Shared::default();
        let answer = crate::join::join_answer(
            run.hash(),
            spec,
            run_dir.info(),
            refusals,
            identities.clone(),
        );
        let io = Io {
            transitions: link.receiver(Service::Transitions)?,
            priorities: link.receiver(Service::Priorities)?,
            requests: link.receiver(Service::SampleRequest)?,
            control: link.receiver(Service::Control)?,
            replies: link.sender(Service::SampleReply)?,
            status: link.sender(Service::ReplayStatus)?,
            stop: link.sender(Service::Stop)?,
            acks: link.sender(Service::Acks)?,
            actors: link.sender(Service::Actors)?,
            eval_reports: link.sender(Service::EvalReports)?,
            wake: link.wake(Role::Replay)?,
            _join: link.serve(Service::Join, answer)?,
            weights: link.relay(Service::Weights)?,
            _link: link,
        };
        if !cfg.transport.listen.is_empty() {
            tracing::info!(
                listen = ?cfg.transport.listen,
                run = run.as_str(),
                "listening for actors on other hosts: apex-actor --connect ENDPOINT --run-id {}",
                run.as_str()
            );
        }
        let state = State {
            replay,
            limiter,
            expect: Expect {
                run: run.hash(),
                obs_dim,
                act_dim,
            },
            spec_hash: spec.hash(),
            refused: HashSet::new(),
            identities,
            hellos: HashSet::new(),
            streams: streams
                .into_iter()
                .map(|(actor, stream, seq)| {
                    (actor, Stream::recovered(metrics, actor, stream, seq + 1))
                })
                .collect(),
            overflowed: 0,
            denied: 0,
            weights_answers: 0,
            rng: StdRng::seed_from_u64(seed ^ 0x7e91a7),
            pending: VecDeque::new(),
            sample: PrioritizedBatch::default(),
            buf: Vec::new(),
            links: Links::new(metrics),
            rejected: 0,
            restarted: resume,
            incarnation: rand::random::<u64>().max(1),
            status_sent: None,
            persist,
            recovery,
            lost_at_restart,
            eval_reports: Vec::new(),
            m: ServerMetrics::new(metrics),
        };
        Ok(Self { io, state })
    }

    pub fn stats(&self) -> ServerStats {
        let (st, m) = (&self.state, &self.state.m);
        ServerStats {
            batches_received: m.batches.get(),
            transitions_received: m.transitions.get(),
            rejected: st.rejected,
            evicted: m.evicted.get(),
            size: st.replay.len() as u64,
            sampled_batches: m.sampled.get(),
            priority_updates: m.priority_updates.get(),
            stale_priorities: m.stale_priorities.get(),
            actor_hellos: m.actors.get(),
            stream_duplicates: st.streams.values().map(|s| s.duplicates.get()).sum(),
            stream_gaps: st.streams.values().map(|s| s.gaps.get()).sum(),
            remote_overflowed: m.overflowed.get(),
            acl_denied: m.denied.get(),
            unclaimed: m.unclaimed.get(),
            weights_answers: m.weights_answers.get(),
            trained_from: st.limiter.trained_from(),
            persistence: st.persist.as_ref().map(segments::Persist::stats),
            recovery: st.recovery.clone(),
            lost_at_restart: st.lost_at_restart.get(),
        }
    }

    /// Writes the priorities, closes the open segment and waits for the disk; the stats then.
    pub fn close(mut self) -> ServerStats {
        if let Some(p) = self.state.persist.take() {
            let state = self.state.replay.priority_state();
            let stats = p.close(state);
            let mut s = self.stats();
            s.persistence = Some(stats);
            return s;
        }
        self.stats()
    }

    /// Serves until `stop` is set, then tells the actors the run is over.
    pub fn run(&mut self, stop: &AtomicBool) -> Result<(), ServerError> {
        while !stop.load(Ordering::Relaxed) {
            self.io.wake.wait(IDLE_WAIT)?;
            self.poll()?;
        }
        let mut buf = Vec::new();
        Stop.encode(self.state.expect.run, &mut buf);
        // Said a few times: over zenoh a stop is dropped rather than wait on a busy link.
        for _ in 0..STOP_REPEATS {
            if let Err(e) = self.io.stop.send(&buf) {
                tracing::warn!(error = %e, "could not tell the actors the run is over");
            }
            std::thread::sleep(STOP_EVERY);
        }
        Ok(())
    }

    /// One pass over every queue.
    pub fn poll(&mut self) -> Result<(), ServerError> {
        let (io, st) = (&self.io, &mut self.state);
        if let Some(w) = &io.weights {
            w.pump(|_| true)?;
            (st.m.weights_answers).follow(&mut st.weights_answers, w.answered());
        }
        while st.limiter.can_insert(1) && io.transitions.take_one_from(|o, b| st.ingest(o, b))? {}
        st.acknowledge(&io.acks);
        st.links.expire();
        for e in st.links.take_events() {
            e.encode(st.expect.run, &mut st.buf);
            if let Err(e) = io.actors.send(&st.buf) {
                tracing::debug!(error = %e, "actor event not sent");
            }
        }
        (st.m.overflowed).follow(&mut st.overflowed, io.transitions.overflowed());
        (st.m.denied).follow(&mut st.denied, apex_transport::acl::denied());
        for refusal in apex_transport::acl::take_refusals() {
            tracing::warn!(%refusal, "access control denied a peer of another host");
        }
        io.priorities.drain(|b| st.update_priorities(b))?;
        io.requests.drain(|b| st.request(b))?;
        io.control.drain_from(|o, b| st.control(o, b))?;
        for report in st.eval_reports.drain(..) {
            if let Err(e) = io.eval_reports.send(&report) {
                tracing::warn!(error = %e, "an evaluation report was not passed to the learner");
            }
        }
        while st.serve_one(&io.replies)? {}
        st.publish_status(&io.status);
        if let Some(p) = st.persist.as_mut().filter(|p| p.priorities_due()) {
            p.priorities(st.replay.priority_state());
        }
        st.m.size.set(st.replay.len() as f64);
        st.m.samples_per_insert.set(st.limiter.samples_per_insert());
        Ok(())
    }
}

/// One line of what recovery found; a warning when it could not read everything.
fn report_recovery(r: &RecoveryReport, dir: &Path) {
    tracing::info!(
        dir = %dir.display(),
        segments = r.segments,
        restored = r.rows_restored,
        priorities = r.priorities_restored,
        "replay recovered from its segments"
    );
    if r.keys_missing > 0
        || r.keys_before_oldest > 0
        || r.rows_overlapped > 0
        || !r.damaged.is_empty()
    {
        tracing::warn!(
            keys_missing = r.keys_missing,
            keys_before_oldest = r.keys_before_oldest,
            rows_overlapped = r.rows_overlapped,
            unreadable_bytes = r.unreadable_bytes,
            damaged = ?r.damaged,
            "part of the replay's segments could not be restored"
        );
    }
}

/// One actor's batches, taken in order: a new stream id (the actor restarted) starts over at
/// 0, a repeat (re-sent after a lost ack) or a batch past a gap (one before it was lost on a
/// link) is counted and dropped; the actor re-sends from the acknowledged point.
struct Stream {
    id: u32,
    next: u64,
    /// One past the highest batch number that arrived.
    seen: u64,
    /// Met by a restarted replay, no batch taken since: the actor's next batch may be past
    /// `next` (what it sent in the dead replay's last flush interval is gone, and acknowledged).
    recovered: bool,
    ack_due: bool,
    last_ack: Instant,
    gaps: Counter,
    duplicates: Counter,
}

impl Stream {
    fn new(m: &Metrics, actor: u32, id: u32) -> Self {
        let actor = actor.to_string();
        let labels = [("actor", actor.as_str())];
        Self {
            id,
            next: 0,
            seen: 0,
            recovered: false,
            ack_due: false,
            last_ack: Instant::now(),
            gaps: m.counter(
                "apex_replay_stream_gaps_total",
                "Batches that arrived after a gap in their actor's sequence (dropped; the actor re-sends from the gap).",
                &labels,
            ),
            duplicates: m.counter(
                "apex_replay_stream_duplicates_total",
                "Batches that arrived again after they were taken (dropped, never inserted twice).",
                &labels,
            ),
        }
    }

    /// The stream of `actor` as a restarted replay finds it: taken up to `next` by the
    /// segments (0 if they hold none of it). Until its next batch comes, its acks ask the
    /// actor to send again all it has not had acknowledged.
    fn recovered(m: &Metrics, actor: u32, id: u32, next: u64) -> Self {
        let mut s = Self::new(m, actor, id);
        (s.next, s.seen, s.recovered) = (next, next, true);
        s
    }

    /// Whether the actor should send again from `next`: a batch was lost on the way, or the
    /// replay restarted.
    fn resend(&self) -> bool {
        self.recovered || self.seen > self.next
    }

    /// Goes over to stream `id` if it is another one (the actor restarted).
    fn follow(&mut self, id: u32) {
        if id != self.id {
            self.id = id;
            self.next = 0;
            self.seen = 0;
            self.recovered = false;
        }
        self.ack_due = true;
    }

    /// Whether batch `seq` of stream `id` is the next one (it is then taken): `Some` of the
    /// batches it skipped, which only the first batch of a recovered stream may do (it is
    /// taken wherever it is).
    fn takes(&mut self, id: u32, seq: u64) -> Option<u64> {
        self.follow(id);
        let mut skipped = 0;
        if std::mem::take(&mut self.recovered) && seq > self.next {
            skipped = seq - self.next;
            self.next = seq;
        }
        self.seen = self.seen.max(seq + 1);
        if seq < self.next {
            self.duplicates.inc(1);
            return None;
        }
        if seq > self.next {
            self.gaps.inc(1);
            return None;
        }
        self.next += 1;
        Some(skipped)
    }
}

impl State {
    /// Actor `actor`'s stream, made (as stream `id`) on first sight.
    fn stream(&mut self, actor: u32, id: u32) -> &mut Stream {
        let (m, restarted) = (&self.m.metrics, self.restarted);
        self.streams
            .entry(actor)
            .or_insert_with(|| match restarted {
                // The dead replay may have acknowledged batches of this stream without
                // writing any: the actor no longer holds them, so its next batch is taken
                // wherever it is.
                true => Stream::recovered(m, actor, id, 0),
                false => Stream::new(m, actor, id),
            })
    }

    /// Tells every actor whose stream moved how far it is taken, and every other one about
    /// once a second (so an actor tells a throttled replay from a lost link).
    fn acknowledge(&mut self, acks: &Sender) {
        let due = |s: &Stream| s.ack_due || s.last_ack.elapsed() >= ACK_EVERY;
        let evaluator = self.links.evaluator();
        let Ok(ids) = self.identities.lock() else {
            return;
        };
        // A stream a restarted replay recovered is acknowledged once its actor is back (its
        // hello): until then the actor hears nothing and says hello again.
        let streams = self
            .streams
            .iter_mut()
            .filter(|(a, s)| due(s) && ids.held(**a));
        for (&actor, s) in streams {
            s.ack_due = false;
            s.last_ack = Instant::now();
            Ack {
                actor,
                stream: s.id,
                next: s.next,
                resend: s.resend(),
                echo: self.links.echo(actor),
                evaluates: evaluator == Some(actor),
            }
            .encode(self.expect.run, &mut self.buf);
            if let Err(e) = acks.send(&self.buf) {
                tracing::debug!(error = %e, "ack not sent");
            }
        }
    }

    /// Tells the learner where the replay stands: when it starts, at most every
    /// [`ReplayStatus::EVERY`] while transitions come, every second without.
    fn publish_status(&mut self, status: &Sender) {
        let inserted = self.replay.inserted();
        let due = self.status_sent.is_none_or(|(at, sent)| {
            let since = at.elapsed();
            since >= STATUS_IDLE_EVERY || (sent != inserted && since >= ReplayStatus::EVERY)
        });
        if !due {
            return;
        }
        self.status_sent = Some((Instant::now(), inserted));
        ReplayStatus {
            incarnation: self.incarnation,
            inserted,
            size: self.replay.len() as u64,
        }
        .encode(self.expect.run, &mut self.buf);
        if let Err(e) = status.refresh().and_then(|_| status.send(&self.buf)) {
            tracing::debug!(error = %e, "replay status not sent");
        }
    }

    fn reject(&mut self, service: Service, e: &WireError) {
        self.refuse(service, e.reason(), e)
    }

    /// Counts a message refused for `reason`; the first of each kind is logged, the counter
    /// tells how many followed.
    fn refuse(&mut self, service: Service, reason: &'static str, why: &dyn std::fmt::Display) {
        self.rejected += 1;
        let c = self.m.rejected(service, reason);
        if c.get() == 0 {
            tracing::warn!(service = service.name(), error = %why, "message rejected");
        }
        c.inc(1);
    }

    /// Whether `origin` may speak for `actor` ([`crate::identity`]); if not, nothing of `actor`
    /// is touched, and the message is refused as `not_its_actor` (another process holds it)
    /// or counted as unclaimed (nobody does yet).
    fn speaks_for(&mut self, service: Service, origin: Origin, actor: u32) -> bool {
        use crate::identity::Speaks;
        let speaks = match self.identities.lock() {
            Ok(mut ids) => ids.speaks_for(origin, actor),
            Err(_) => Speaks::Unclaimed,
        };
        match speaks {
            Speaks::Yes => return true,
            Speaks::Unclaimed => self.m.unclaimed.inc(1),
            Speaks::NotItsActor => {
                let why = format!(
                    "{origin:?} sent a message as actor {actor}, which another process holds"
                );
                self.refuse(service, "not_its_actor", &why);
            }
        }
        false
    }

    fn ingest(&mut self, origin: Origin, bytes: &[u8]) {
        // Read in place from shared memory: the only copy is into the replay's storage.
        let batch = match TransitionBatch::view(bytes, &self.expect) {
            Ok(b) => b,
            Err(e) => return self.reject(Service::Transitions, &e),
        };
        let b = batch.batch();
        if !self.speaks_for(Service::Transitions, origin, b.actor) {
            return;
        }
        self.links.received(b.actor, bytes.len());
        match self.stream(b.actor, b.stream).takes(b.stream, b.seq) {
            None => return,
            Some(0) => {}
            Some(lost) => self.lost_at_restart.inc(lost),
        }
        if !self.refused.is_empty() && self.refused.contains(&b.actor) {
            let e = WireError::OtherSpec {
                what: "env spec",
                expected: self.spec_hash,
                got: 0,
            };
            return self.reject(Service::Transitions, &e);
        }
        let before = self.replay.len() as u64;
        match self.replay.insert_view(&batch) {
            Ok(first_key) => {
                if let Some(p) = &mut self.persist {
                    p.append(first_key, &b);
                }
                let n = batch.len() as u64;
                self.limiter.inserted(n);
                self.m.batches.inc(1);
                self.m.transitions.inc(n);
                self.m.evicted.inc(before + n - self.replay.len() as u64);
            }
            // The view's dims were checked against this run; a mismatch is a bug, not input.
            Err(e) => tracing::error!(error = %e, "batch refused by the replay"),
        }
    }

    fn update_priorities(&mut self, bytes: &[u8]) {
        let u = match PriorityUpdate::decode(bytes, self.expect.run) {
            Ok(u) => u,
            Err(e) => return self.reject(Service::Priorities, &e),
        };
        self.links.learner_at(u.grad_step);
        match self.replay.update_priorities(&u.keys, &u.priorities) {
            Ok(o) => {
                self.m.priority_updates.inc(o.applied as u64);
                self.m.stale_priorities.inc(o.stale as u64);
            }
            Err(e) => tracing::warn!(error = %e, "priority update refused"),
        }
    }

    fn request(&mut self, bytes: &[u8]) {
        match SampleRequest::decode(bytes, self.expect.run) {
            // A learner keeps a few requests in flight; thousands are a runaway client.
            Ok(_) if self.pending.len() >= MAX_PENDING => self.reject(
                Service::SampleRequest,
                &WireError::Insane {
                    field: "pending requests",
                    value: self.pending.len() as u64,
                },
            ),
            // Asked again by a learner that saw this replay start while it held the request
            // already (it re-asks what the replay before it took): held, not doubled.
            Ok(r) if self.pending.iter().any(|p| p.seq == r.seq) => {}
            Ok(r) => self.pending.push_back(r),
            Err(e) => self.reject(Service::SampleRequest, &e),
        }
    }

    fn control(&mut self, origin: Origin, bytes: &[u8]) {
        let kind = apex_proto::wire::Header::peek(bytes).map(|h| h.kind);
        match kind {
            Ok(Kind::Hello) => match Hello::decode(bytes, self.expect.run) {
                Ok(h) => match h.check(self.spec_hash, None) {
                    Ok(()) => {
                        let claimed = match self.identities.lock() {
                            Ok(mut ids) => ids.claim(origin, &h),
                            Err(_) => Err("the replay is stopping".into()),
                        };
                        if let Err(why) = claimed {
                            return self.refuse(Service::Control, "not_its_actor", &why);
                        }
                        self.refused.remove(&h.id);
                        // Acknowledged from now on, before its first batch is taken: an
                        // actor that hears nothing takes the link to be down.
                        self.stream(h.id, h.stream).follow(h.stream);
                        // Actors repeat their hello until they hear from the replay.
                        if self.hellos.insert((h.id, h.pid)) {
                            self.m.actors.inc(1);
                            tracing::info!(
                                actor = h.id,
                                pid = h.pid,
                                host = h.host,
                                "actor connected"
                            );
                            self.links.joined(&h);
                        }
                    }
                    Err(e) => {
                        tracing::error!(actor = h.id, pid = h.pid, error = %e, "actor refused");
                        self.refused.insert(h.id);
                        self.reject(Service::Control, &e);
                    }
                },
                Err(e) => self.reject(Service::Control, &e),
            },
            Ok(Kind::Heartbeat) => match Heartbeat::decode(bytes, self.expect.run) {
                Ok(hb) if !self.speaks_for(Service::Control, origin, hb.actor) => {}
                Ok(hb) => {
                    self.links.heartbeat(&hb, bytes.len());
                    // Answered at once, so the echo times the link, not the ack period.
                    if let Some(s) = self.streams.get_mut(&hb.actor) {
                        s.ack_due = true;
                    }
                }
                Err(e) => self.reject(Service::Control, &e),
            },
            // Checked here, passed on to the learner as it came.
            Ok(Kind::EvalReport) => match EvalReport::decode(bytes, self.expect.run) {
                Ok(r) if !self.speaks_for(Service::Control, origin, r.actor) => {}
                Ok(r) => {
                    tracing::debug!(actor = r.actor, id = r.id, "evaluation report");
                    self.eval_reports.push(bytes.to_vec());
                }
                Err(e) => self.reject(Service::Control, &e),
            },
            Ok(other) => self.reject(
                Service::Control,
                &WireError::WrongKind {
                    expected: Kind::Heartbeat,
                    got: other,
                },
            ),
            Err(e) => self.reject(Service::Control, &e),
        }
    }

    /// Answers the oldest pending request with one minibatch, if the limiter allows.
    fn serve_one(&mut self, replies: &Sender) -> Result<bool, ServerError> {
        let Some(req) = self.pending.front_mut() else {
            return Ok(false);
        };
        let (n, draw) = (req.batch_size as usize, req.draw);
        if self.replay.is_empty() || !self.limiter.can_sample(n as u64, draw) {
            return Ok(false);
        }
        let seq = req.seq;
        req.batches -= 1;
        if req.batches == 0 {
            self.pending.pop_front();
        }
        self.replay.sample(n, &mut self.rng, &mut self.sample)?;
        if draw == Draw::Update && self.limiter.trained_from().is_none() {
            tracing::info!(
                warm_up = self.replay.inserted(),
                "the learner's first update: the warm-up is over"
            );
        }
        self.limiter.sampled(n as u64, draw);
        let reply = SampleReplyRef {
            seq,
            sample: &self.sample,
        };
        let (d, a) = (self.expect.obs_dim, self.expect.act_dim);
        if let Err(e) = reply.encode(self.expect.run, d, a, &mut self.buf) {
            tracing::error!(error = %e, "could not encode a sample reply");
            return Ok(true);
        }
        replies.send(&self.buf)?;
        self.m.sampled.inc(1);
        Ok(true)
    }
}

#[cfg(test)]
mod tests {
    use super::Stream;
    use apex_telemetry::Metrics;

    #[test]
    fn a_stream_takes_batches_in_order_and_only_after_a_restart_skips_ahead() {
        let m = Metrics::new();
        let mut live = Stream::new(&m, 1, 7);
        assert_eq!(live.takes(7, 0), Some(0));
        assert_eq!(live.takes(7, 2), None, "a gap waits for the batch it lacks");
        assert!(live.resend());
        assert_eq!(live.takes(7, 1), Some(0));
        assert_eq!(live.takes(7, 1), None, "never twice");
        // Rebuilt from the segments up to batch 4; the dead replay acknowledged up to 8.
        let mut rebuilt = Stream::recovered(&m, 2, 7, 5);
        assert!(rebuilt.resend());
        assert_eq!(rebuilt.takes(7, 9), Some(4));
        assert_eq!(
            rebuilt.takes(7, 11),
            None,
            "skipping ahead is for the first batch only"
        );
        assert_eq!(rebuilt.takes(7, 10), Some(0));
        // None of its batches reached the segments, all were acknowledged: the actor's oldest
        // held batch starts it.
        let mut unseen = Stream::recovered(&m, 3, 7, 0);
        assert_eq!(unseen.takes(7, 6), Some(6));
        // An actor that restarted sends a new stream from 0.
        assert_eq!(unseen.takes(8, 0), Some(0));
    }
}
