//! An actor's batches on their way to the replay, kept until the replay acknowledges them
//! ([`Ack`]): at most `window` unacknowledged at once, the rest in a bounded spool.
//!
//! The window is the back-pressure: a replay that takes batches slowly (its rate limiter)
//! acknowledges slowly, the window fills, and the actor waits with one batch spooled. A link
//! that goes silent (down, or the replay stopped) lets the spool grow to its limit while the
//! envs keep stepping; at the limit the actor pauses its envs ([`SpoolFull::Pause`], the
//! default: nothing collected is lost) or drops its oldest spooled batch, counted
//! ([`SpoolFull::DropOldest`]: the envs keep stepping, as a robot that must not stop might).
//! A batch is numbered when it leaves the spool, so a dropped one leaves no gap in the stream.
//!
//! Re-sending covers a lost link: the replay takes a stream's batches in order only, and
//! acknowledges about once a second even when nothing moved. An ack that asks for a `resend`
//! (a batch was lost, or the replay restarted and lost its last flush interval): everything
//! from its `next` is sent again. No ack for
//! [`SILENCE`] says the link is down: over zenoh the window is sent again (and again, every
//! [`SILENCE`], until acks return); on this host, where iceoryx2 loses nothing, it is not
//! (the copies would wait for room in a dead replay's queue). A live replay that is only slow
//! keeps acknowledging the same `next` and gets no repeats.
//!
//! The outbox also keeps the actor's view of its link ([`LinkStatus`], sent in each
//! heartbeat): the round trip (the replay echoes the heartbeat's clock in its next ack), the
//! bytes of acks received, and how often the link came back after a silence.

use apex_proto::wire::{Ack, Header};
use apex_telemetry::{Counter, Gauge, Metrics};
use apex_transport::{Receiver, Sender, TransportError};
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::time::{Duration, Instant};

/// What an actor does when its spool is full.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SpoolFull {
    /// Stop stepping the envs until the replay takes more: nothing is lost.
    #[default]
    Pause,
    /// Keep stepping; drop the oldest spooled batch (counted).
    DropOldest,
}

/// No acknowledgement for this long: the link is taken to be down.
pub const SILENCE: Duration = Duration::from_secs(3);
/// Re-sends an ack asks for are at least this far apart (the re-sent batches need a
/// round trip to show up in an ack).
const GAP_RESEND_EVERY: Duration = Duration::from_millis(500);

/// What became of an outbox's transitions.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct OutboxStats {
    /// Dropped at a full spool (`drop_oldest`).
    pub dropped: u64,
    /// Batches sent again.
    pub resent: u64,
    /// Still held, sent or not, never acknowledged (the replay stopped first).
    pub unacknowledged: u64,
    /// Times the link came back after a silence.
    pub reconnects: u64,
}

pub struct Outbox {
    tx: Sender,
    acks: Receiver,
    actor: u32,
    run: u64,
    stream: u32,
    next_seq: u64,
    /// Sent and not yet acknowledged, oldest first, with their numbers.
    inflight: VecDeque<(u64, Vec<u8>)>,
    /// Encoded, not numbered, not sent: the window is full.
    spool: VecDeque<Vec<u8>>,
    window: usize,
    spool_limit: usize,
    last_ack: Instant,
    last_resend: Instant,
    /// Whether the replay has acknowledged anything of this stream yet.
    heard: bool,
    /// Whether the link is taken to be down (silent after it was heard).
    down: bool,
    /// Whether the replay's newest ack names this actor the one that evaluates.
    evaluates: bool,
    /// The actor's clock, which heartbeats carry and acks echo.
    epoch: Instant,
    last_echo: u64,
    rtt: Option<Duration>,
    bytes_in: u64,
    m: OutboxMetrics,
}

/// The actor's view of its link, as its heartbeats report it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct LinkStatus {
    /// The last round trip, if one was timed.
    pub rtt: Option<Duration>,
    pub reconnects: u64,
    /// Batches not yet sent.
    pub spooled: u64,
    /// Bytes of acknowledgements received.
    pub bytes_in: u64,
}

struct OutboxMetrics {
    spool: Gauge,
    inflight: Gauge,
    resent: Counter,
    dropped: Counter,
    up: Gauge,
    rtt: Gauge,
    reconnects: Counter,
}

impl Outbox {
    /// The outbox of `actor`'s stream `stream` in run `run` (its hash), sending on `tx` and
    /// reading the replay's acknowledgements from `acks`.
    pub fn new(
        (tx, acks): (Sender, Receiver),
        (actor, run, stream): (u32, u64, u32),
        window: usize,
        spool_limit: usize,
        m: &Metrics,
    ) -> Self {
        Self {
            tx,
            acks,
            actor,
            run,
            stream,
            next_seq: 0,
            inflight: VecDeque::new(),
            spool: VecDeque::new(),
            window: window.max(1),
            spool_limit: spool_limit.max(1),
            last_ack: Instant::now(),
            last_resend: Instant::now(),
            heard: false,
            down: false,
            evaluates: false,
            epoch: Instant::now(),
            last_echo: 0,
            rtt: None,
            bytes_in: 0,
            m: OutboxMetrics {
                spool: m.gauge(
                    "apex_actor_spool_batches",
                    "Batches waiting to be sent (the replay's window is full or the link is down).",
                    &[],
                ),
                inflight: m.gauge(
                    "apex_actor_inflight_batches",
                    "Batches sent and not yet acknowledged by the replay.",
                    &[],
                ),
                resent: m.counter(
                    "apex_actor_batches_resent_total",
                    "Batches sent again (a gap the replay reported, or a silent link).",
                    &[],
                ),
                dropped: m.counter(
                    "apex_actor_transitions_dropped_total",
                    "Transitions dropped by the actor, by reason.",
                    &[("reason", "spool_full")],
                ),
                up: m.gauge(
                    "apex_actor_link_up",
                    "1 while the replay acknowledges, 0 after a silence (the link is taken to be down).",
                    &[],
                ),
                rtt: m.gauge(
                    "apex_actor_link_rtt_seconds",
                    "Round trip of a heartbeat to the replay and its echo in an ack.",
                    &[],
                ),
                reconnects: m.counter(
                    "apex_actor_link_reconnects_total",
                    "Times the link came back after a silence.",
                    &[],
                ),
            },
        }
    }

    /// Microseconds on the actor's clock, for a heartbeat's `sent_us` (never 0).
    pub fn clock_us(&self) -> u64 {
        self.epoch.elapsed().as_micros() as u64 + 1
    }

    /// The link as this outbox sees it.
    pub fn link(&self) -> LinkStatus {
        LinkStatus {
            rtt: self.rtt,
            reconnects: self.m.reconnects.get(),
            spooled: self.spool.len() as u64,
            bytes_in: self.bytes_in,
        }
    }

    /// The stream this outbox numbers batches in.
    pub fn stream(&self) -> u32 {
        self.stream
    }

    /// Queues an encoded batch (its header's number is set when it is sent).
    pub fn push(&mut self, encoded: Vec<u8>) {
        self.spool.push_back(encoded);
    }

    /// Whether the spool holds its limit: `spool_limit` batches while the link is silent,
    /// one while acks arrive (a replay that acknowledges but does not take more is throttling
    /// this actor: running ahead would only queue stale data).
    pub fn full(&self) -> bool {
        let limit = if self.silent() { self.spool_limit } else { 1 };
        self.spool.len() >= limit
    }

    /// Whether the replay names this actor the one that runs the learner's evaluations (and
    /// the link is up).
    pub fn evaluates(&self) -> bool {
        self.evaluates && !self.silent()
    }

    /// Whether the replay has not acknowledged anything for [`SILENCE`] (the link is down).
    pub fn silent(&self) -> bool {
        self.last_ack.elapsed() >= SILENCE
    }

    /// Drops the oldest spooled batch; returns how many rows it held (`rows` reads them).
    pub fn drop_oldest(&mut self, rows: impl Fn(&[u8]) -> usize) {
        if let Some(b) = self.spool.pop_front() {
            self.m.dropped.inc(rows(&b) as u64);
        }
    }

    /// Takes an acknowledgement of this stream.
    fn acked(&mut self, ack: &Ack) -> Result<(), TransportError> {
        if ack.actor != self.actor || ack.stream != self.stream {
            return Ok(());
        }
        if self.down {
            self.down = false;
            self.m.reconnects.inc(1);
            tracing::info!(
                actor = self.actor,
                silent_s = self.last_ack.elapsed().as_secs(),
                spooled = self.spool.len(),
                "the replay answers again: sending what was held"
            );
        }
        self.heard = true;
        self.evaluates = ack.evaluates;
        self.m.up.set(1.0);
        self.last_ack = Instant::now();
        if ack.echo > self.last_echo {
            self.last_echo = ack.echo;
            let rtt = Duration::from_micros(self.clock_us().saturating_sub(ack.echo));
            self.rtt = Some(rtt);
            self.m.rtt.set(rtt.as_secs_f64());
        }
        while self
            .inflight
            .front()
            .is_some_and(|(seq, _)| *seq < ack.next)
        {
            self.inflight.pop_front();
        }
        if ack.resend && self.last_resend.elapsed() >= GAP_RESEND_EVERY {
            self.resend()?;
        }
        Ok(())
    }

    /// Takes the replay's acknowledgements, sends what the window allows, and the window
    /// again after a silence.
    pub fn pump(&mut self) -> Result<(), TransportError> {
        let (run, mut acks, mut bytes) = (self.run, Vec::new(), 0);
        self.acks.drain(|b| {
            bytes += b.len() as u64;
            if let Ok(a) = Ack::decode(b, run) {
                acks.push(a);
            }
        })?;
        self.bytes_in += bytes;
        for a in &acks {
            self.acked(a)?;
        }
        if self.heard && !self.down && self.silent() {
            self.down = true;
            self.m.up.set(0.0);
            tracing::warn!(
                actor = self.actor,
                "no acknowledgement for {} s: the link is taken to be down; holding batches",
                SILENCE.as_secs()
            );
        }
        // On this host a silent replay is stopped or dead, not behind a lossy link: a second
        // copy of the window would only wait for room in the queue of a replay that may never
        // read it again; a restarted one asks for what it lacks (`resend`).
        if self.tx.may_lose()
            && !self.inflight.is_empty()
            && self.last_ack.elapsed() >= SILENCE
            && self.last_resend.elapsed() >= SILENCE
        {
            tracing::debug!(
                batches = self.inflight.len(),
                "no acknowledgement for a while: sending the window again"
            );
            self.resend()?;
        }
        while self.inflight.len() < self.window
            && let Some(mut b) = self.spool.pop_front()
        {
            Header::restamp(&mut b, self.next_seq);
            self.tx.send(&b)?;
            self.inflight.push_back((self.next_seq, b));
            self.next_seq += 1;
        }
        self.m.spool.set(self.spool.len() as f64);
        self.m.inflight.set(self.inflight.len() as f64);
        Ok(())
    }

    fn resend(&mut self) -> Result<(), TransportError> {
        self.last_resend = Instant::now();
        for (_, b) in &self.inflight {
            self.tx.send(b)?;
        }
        self.m.resent.inc(self.inflight.len() as u64);
        Ok(())
    }

    /// Its counts so far; `rows` reads an encoded batch's row count.
    pub fn stats(&self, rows: impl Fn(&[u8]) -> usize) -> OutboxStats {
        let held = self.inflight.iter().map(|(_, b)| b).chain(&self.spool);
        OutboxStats {
            dropped: self.m.dropped.get(),
            resent: self.m.resent.get(),
            unacknowledged: held.map(|b| rows(b) as u64).sum(),
            reconnects: self.m.reconnects.get(),
        }
    }

    /// Whether the replay has acknowledged this stream at all (it knows this actor).
    pub fn acknowledged(&self) -> bool {
        self.heard
    }

    /// Whether everything sent was acknowledged and nothing waits.
    pub fn is_empty(&self) -> bool {
        self.inflight.is_empty() && self.spool.is_empty()
    }
}
