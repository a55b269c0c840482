//! The replay's view of each actor's link, local or remote, from what the actor sends: its
//! heartbeats (about once a second, also while it waits on a full spool) and its batches.
//! An actor whose heartbeats stop for [`LEASE`] is taken to be down — a half-open
//! connection is noticed this way too, and nothing of the replay waits on it meanwhile.
//!
//! Per actor, in `/metrics`: `apex_actor_link_up`, `apex_actor_link_rtt_seconds` (timed by
//! the actor: its heartbeat's clock comes back in the next [`apex_proto::wire::Ack`]),
//! `apex_actor_link_bytes_total{direction}` (`out`: what the replay received from it; `in`:
//! what the actor says it received, weights and acks), `apex_actor_link_reconnects_total`,
//! `apex_actor_spool_batches`, and how stale its weights are: `apex_actor_weight_lag` in
//! grad steps and `apex_actor_weight_age_seconds`, the time since the learner moved past the
//! version the actor acts with.
//!
//! Joins and each link going down or coming back are also events ([`Links::take_events`])
//! that the replay publishes for the run's output.

use apex_proto::wire::{ActorChange, ActorEvent, Heartbeat, Hello};
use apex_telemetry::{Counter, Gauge, Metrics};
use std::collections::{HashMap, VecDeque};
use std::time::{Duration, Instant};

/// No heartbeat for this long: the actor's link is down.
pub const LEASE: Duration = Duration::from_secs(5);

pub(crate) struct Links {
    actors: HashMap<u32, ActorLink>,
    learner: LearnerClock,
    events: Vec<ActorEvent>,
    metrics: Metrics,
}

struct ActorLink {
    pid: u32,
    host: String,
    last_heartbeat: Instant,
    up: bool,
    /// The newest heartbeat's `sent_us`, echoed in acks.
    echo: u64,
    /// The actor's own totals at its last heartbeat (the counters follow them).
    reported_bytes_in: u64,
    reported_reconnects: u64,
    m: LinkMetrics,
}

struct LinkMetrics {
    up: Gauge,
    rtt: Gauge,
    spool: Gauge,
    lag: Gauge,
    age: Gauge,
    bytes_out: Counter,
    bytes_in: Counter,
    reconnects: Counter,
}

impl LinkMetrics {
    fn new(m: &Metrics, actor: u32) -> Self {
        let actor = actor.to_string();
        let a = [("actor", actor.as_str())];
        let bytes = |direction| {
            m.counter(
                "apex_actor_link_bytes_total",
                "Bytes of an actor's link: out = received by the replay from it, in = received by the actor (weights, acks), as it reports.",
                &[("actor", actor.as_str()), ("direction", direction)],
            )
        };
        Self {
            up: m.gauge("apex_actor_link_up", "1 while the actor's heartbeats arrive (within the lease), 0 after.", &a),
            rtt: m.gauge("apex_actor_link_rtt_seconds", "Round trip actor → replay → actor, timed by the actor.", &a),
            spool: m.gauge("apex_actor_spool_batches", "Batches the actor holds unsent (window full, or its link down).", &a),
            lag: m.gauge("apex_actor_weight_lag", "Learner grad steps since the weights an actor acts with.", &a),
            age: m.gauge("apex_actor_weight_age_seconds", "Seconds since the learner moved past the weights an actor acts with (0: it has the newest).", &a),
            bytes_out: bytes("out"),
            bytes_in: bytes("in"),
            reconnects: m.counter("apex_actor_link_reconnects_total", "Times the actor's link came back after a silence, as the actor counts them.", &a),
        }
    }
}

impl Links {
    pub(crate) fn new(metrics: &Metrics) -> Self {
        Self {
            actors: HashMap::new(),
            learner: LearnerClock::default(),
            events: Vec::new(),
            metrics: metrics.clone(),
        }
    }

    fn link(&mut self, actor: u32) -> &mut ActorLink {
        let m = &self.metrics;
        self.actors.entry(actor).or_insert_with(|| ActorLink {
            pid: 0,
            host: String::new(),
            last_heartbeat: Instant::now(),
            up: true,
            echo: 0,
            reported_bytes_in: 0,
            reported_reconnects: 0,
            m: LinkMetrics::new(m, actor),
        })
    }

    /// An actor process's hello, accepted for the first time.
    pub(crate) fn joined(&mut self, hello: &Hello) {
        let l = self.link(hello.id);
        (l.pid, l.host) = (hello.pid, hello.host.clone());
        l.last_heartbeat = Instant::now();
        self.event(hello.id, ActorChange::Joined);
    }

    fn event(&mut self, actor: u32, change: ActorChange) {
        if let Some(l) = self.actors.get(&actor) {
            self.events.push(ActorEvent {
                actor,
                pid: l.pid,
                change,
                host: l.host.clone(),
            });
        }
    }

    /// The joins and link changes since the last call.
    pub(crate) fn take_events(&mut self) -> Vec<ActorEvent> {
        std::mem::take(&mut self.events)
    }

    /// A heartbeat of `len` bytes.
    pub(crate) fn heartbeat(&mut self, hb: &Heartbeat, len: usize) {
        let (lag, age) = (
            self.learner.step().saturating_sub(hb.weight_version),
            self.learner.age(hb.weight_version),
        );
        let l = self.link(hb.actor);
        l.last_heartbeat = Instant::now();
        let back = !l.up;
        l.up = true;
        l.echo = hb.sent_us;
        l.m.up.set(1.0);
        l.m.rtt.set(hb.rtt_us as f64 * 1e-6);
        l.m.spool.set(hb.spooled as f64);
        l.m.lag.set(lag as f64);
        l.m.age.set(age.as_secs_f64());
        l.m.bytes_out.inc(len as u64);
        // A restarted actor starts its totals over: counted from there.
        (l.m.bytes_in).follow(&mut l.reported_bytes_in, hb.bytes_in);
        (l.m.reconnects).follow(&mut l.reported_reconnects, hb.reconnects as u64);
        if back {
            tracing::info!(actor = hb.actor, "actor's link is back");
            self.event(hb.actor, ActorChange::LinkBack);
        }
    }

    /// `len` bytes of transitions from `actor`.
    pub(crate) fn received(&mut self, actor: u32, len: usize) {
        self.link(actor).m.bytes_out.inc(len as u64);
    }

    /// The actor that runs the evaluations the learner orders: the lowest id whose link is up.
    pub(crate) fn evaluator(&self) -> Option<u32> {
        self.actors
            .iter()
            .filter(|(_, l)| l.up)
            .map(|(&a, _)| a)
            .min()
    }

    /// The `sent_us` of `actor`'s newest heartbeat, for its next ack (0: none yet).
    pub(crate) fn echo(&self, actor: u32) -> u64 {
        self.actors.get(&actor).map_or(0, |l| l.echo)
    }

    /// The learner's newest grad step, as its priority updates say.
    pub(crate) fn learner_at(&mut self, step: u64) {
        self.learner.at(step, Instant::now());
    }

    /// Marks the actors whose lease ran out as down.
    pub(crate) fn expire(&mut self) {
        let mut down = Vec::new();
        for (&actor, l) in self.actors.iter_mut() {
            if l.up && l.last_heartbeat.elapsed() >= LEASE {
                l.up = false;
                l.m.up.set(0.0);
                tracing::warn!(
                    actor,
                    silent_s = l.last_heartbeat.elapsed().as_secs(),
                    "actor's link is down (no heartbeat): its batches are taken again when it returns"
                );
                down.push(actor);
            }
        }
        for actor in down {
            self.event(actor, ActorChange::LinkDown);
        }
    }
}

/// When the learner reached each grad step, as far back as [`LearnerClock::KEPT`] marks.
#[derive(Default)]
struct LearnerClock {
    /// (step, when first seen), steps increasing.
    marks: VecDeque<(u64, Instant)>,
}

impl LearnerClock {
    /// Marks at most this often; with [`LearnerClock::KEPT`] about 17 minutes of history.
    const EVERY: Duration = Duration::from_millis(250);
    const KEPT: usize = 4096;

    fn step(&self) -> u64 {
        self.marks.back().map_or(0, |&(s, _)| s)
    }

    /// The learner is at `step` at `now`. A mark closer than [`LearnerClock::EVERY`] to the
    /// one before it is replaced (times are then late by less than that).
    fn at(&mut self, step: u64, now: Instant) {
        if self.marks.back().is_some_and(|&(s, _)| step <= s) {
            return;
        }
        let n = self.marks.len();
        if n >= 2 && now.duration_since(self.marks[n - 2].1) < Self::EVERY {
            self.marks.pop_back();
        }
        self.marks.push_back((step, now));
        if self.marks.len() > Self::KEPT {
            self.marks.pop_front();
        }
    }

    /// Since when the learner is past `version`: 0 if it is not; from the oldest mark if
    /// `version` is older than the history.
    fn age(&self, version: u64) -> Duration {
        let first_past = self.marks.iter().find(|&&(s, _)| s > version);
        first_past.map_or(Duration::ZERO, |&(_, t)| t.elapsed())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_age_from_when_the_learner_moved_past_them() {
        let mut c = LearnerClock::default();
        let t0 = Instant::now() - Duration::from_secs(10);
        let ms = |m| t0 + Duration::from_millis(m);
        c.at(100, t0);
        c.at(200, ms(4000));
        c.at(210, ms(4100));
        // Within EVERY of the mark before: replaces 210's mark.
        c.at(220, ms(4200));
        c.at(90, ms(9000));
        assert_eq!(c.step(), 220);
        assert_eq!(c.marks.len(), 3);
        let age = |v| c.age(v).as_secs_f64();
        assert_eq!(age(220), 0.0);
        assert!((age(150) - 6.0).abs() < 0.2, "{}", age(150));
        assert!((age(205) - 5.8).abs() < 0.2, "{}", age(205));
        // Older than the history: from its oldest mark.
        assert!((age(50) - 10.0).abs() < 0.2, "{}", age(50));
        // Updates many times a second keep one mark per EVERY, not one per update.
        let mut fast = LearnerClock::default();
        for i in 0..1000 {
            fast.at(i + 1, ms(i * 10));
        }
        assert!(
            (38..=45).contains(&fast.marks.len()),
            "{}",
            fast.marks.len()
        );
    }
}
