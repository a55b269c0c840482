//! Carries the bytes of [`apex_proto::wire`] messages between the processes of a run, over two
//! carriers behind one interface: iceoryx2 shared memory between the processes of one host,
//! and zenoh between hosts. A role opens a [`Link`] and asks it for a [`Sender`] or a
//! [`Receiver`] of a [`Service`]; it never learns which carrier moves a message. The replay
//! receives transitions from local and remote actors through one receiver, the learner's
//! weights reach both through one sender.
//!
//! Which carriers a link has follows from the run's config and the process's role:
//! - every process of the run's host speaks iceoryx2;
//! - with `transport.listen` set, the replay is also the run's zenoh router on those endpoints:
//!   remote actors send it transitions, and it relays the learner's weights to them
//!   ([`Link::relay`]);
//! - a remote actor ([`Link::remote`]) speaks zenoh only, to the endpoint it was given;
//! - several actors on one remote host can share one weights download: the host's relay
//!   pulls them over zenoh and publishes them on the host's iceoryx2, where its actors take
//!   them ([`Link::with_host_relay`]); every other service of theirs still crosses hosts.
//!
//! Only transitions, control, weights, acks, stop and join cross hosts ([`net`]); sampling
//! and priorities stay between the replay and the learner on their host.
//!
//! Every receiving role has one *wake* event (`apex/<run>/wake-<role>`): a sender notifies it
//! after each message, and the receiver sleeps on it instead of polling, which matters when
//! actors oversubscribe the cores. Messages from zenoh raise the same event.
//!
//! Pitfalls this crate exists to handle (see ARCHITECTURE.md, measured before this code):
//! iceoryx2 silently drops messages published before a subscriber connected, so senders
//! [`Sender::wait_for_receivers`] first; its default limits (2 publishers, buffer 2) do not
//! suit many actors, so every service's limits come from [`TransportConfig`]; killed
//! processes leave `/dev/shm/iox2_*` files, which [`Link::new`] cleans up. One such file stays
//! by design: `iox2_<domain hash>_node.0_10_0.global_mgmt` (16 bytes), the host's counter of
//! iceoryx2 node ids, which iceoryx2 creates without an owner so that every process of the
//! default domain shares it, and removes only where no such process runs (its `remove` is
//! `unsafe` for that reason). It is neither a run's nor a test's. zenoh finds peers by
//! multicast and gossip unless told not to: both are off.

pub mod acl;
pub mod certs;
mod config;
pub mod env_port;
mod handshake;
mod ipc;
pub mod net;

pub use config::{TlsFiles, TransportConfig, secured};
pub use net::{INSECURE, Served};

use apex_proto::wire::Role;
use apex_proto::{RunId, Service};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    #[error("iceoryx2: {what}: {detail}")]
    Ipc { what: String, detail: String },
    #[error("zenoh: {what}: {detail}")]
    Net { what: String, detail: String },
    #[error(
        "no receiver on {service} after {waited_ms} ms: is the run's apex-replay (or learner) up, with the same --run-id?"
    )]
    NoReceiver { service: String, waited_ms: u128 },
    #[error("{service} is not carried by {carrier}")]
    NotCarried {
        service: &'static str,
        carrier: &'static str,
    },
    #[error("refused by the run: {0}")]
    Refused(String),
    #[error(transparent)]
    Cert(#[from] certs::CertError),
    #[error(
        "TLS handshake with {endpoint} refused: {why} (CA {}, certificate {}: are they the run's CA and a certificate it issued, from `apex certs`?)",
        ca.display(),
        cert.display()
    )]
    Tls {
        endpoint: String,
        why: String,
        ca: std::path::PathBuf,
        cert: std::path::PathBuf,
    },
}

impl TransportError {
    /// Whether the run refused this side (its version, env or certificate): asking again as it
    /// is gets the same answer, unlike a link that is down or a side not up yet.
    pub fn is_refusal(&self) -> bool {
        matches!(self, Self::Refused(_) | Self::Tls { .. } | Self::Cert(_))
    }
}

/// Where a message came from, as its carrier knows it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Origin<'a> {
    /// A process of this host (shared memory): the run's own, trusted.
    Host,
    /// An actor of another host, under the name its link authenticated: its certificate's
    /// common name, which the router's access control ties to the key the message came on
    /// ([`INSECURE`] on a plaintext link, where anyone may say anything).
    Peer(&'a str),
    /// The run's router, to a process of another host.
    Router,
}

pub(crate) fn ipc_err(
    what: impl Into<String>,
) -> impl FnOnce(&dyn std::fmt::Debug) -> TransportError {
    let what = what.into();
    move |e| TransportError::Ipc {
        what,
        detail: format!("{e:?}"),
    }
}

/// One process's attachment to a run, over the carriers its role uses.
pub struct Link {
    ipc: Option<ipc::Link>,
    net: Option<net::Net>,
    /// A remote host's link beside its weights relay: iceoryx2 carries the weights only (under
    /// [`RunId::host_relay`]'s names), zenoh everything else.
    host_relay: bool,
    /// Raised by messages from zenoh for the role this process wakes as.
    signal: Option<(Role, Arc<net::Signal>, Arc<AtomicBool>)>,
}

impl Link {
    /// Joins the run on this host only, named `name` (shown by iceoryx2's tools): local
    /// actors, the launcher, tools. First removes what processes of this host that died left
    /// behind.
    pub fn new(run: &RunId, cfg: &TransportConfig, name: &str) -> Result<Self, TransportError> {
        Ok(Self {
            ipc: Some(ipc::Link::new(run, cfg, name)?),
            net: None,
            host_relay: false,
            signal: None,
        })
    }

    /// [`Link::new`] for the replay or the learner: with `cfg.listen` set, the replay also
    /// listens for other hosts.
    pub fn for_role(
        run: &RunId,
        cfg: &TransportConfig,
        role: Role,
        name: &str,
    ) -> Result<Self, TransportError> {
        let ipc = ipc::Link::new(run, cfg, name)?;
        let side = match role {
            _ if cfg.listen.is_empty() => None,
            Role::Replay => Some(net::Side::Listen(cfg.listen.clone())),
            Role::Learner | Role::Actor => None,
        };
        let net = side.map(|s| net::Net::open(run, cfg, &s)).transpose()?;
        let signal = match (&net, role) {
            (Some(_), Role::Replay) => Some(spawn_waker(run, cfg, role)?),
            _ => None,
        };
        Ok(Self {
            ipc: Some(ipc),
            net,
            host_relay: false,
            signal,
        })
    }

    /// Joins another host's run through its zenoh endpoints (a remote actor). Opening does not
    /// wait for the other side: [`Link::ask`] tells whether it answers.
    pub fn remote(
        run: &RunId,
        cfg: &TransportConfig,
        connect: &[String],
    ) -> Result<Self, TransportError> {
        let net = net::Net::open(run, cfg, &net::Side::Connect(connect.to_vec()))?;
        Ok(Self {
            ipc: None,
            net: Some(net),
            host_relay: false,
            signal: None,
        })
    }

    /// This remote link, joined to its host's weights relay (`cfg`: the run's limits, as the
    /// relay has them). For the relay, [`Link::relay`] then pulls the weights over zenoh and
    /// publishes them on this host; for an actor, its weights receiver takes them from there.
    /// Either may start first: the actors' receivers connect to a relay that comes (or comes
    /// back) later.
    pub fn with_host_relay(
        mut self,
        run: &RunId,
        cfg: &TransportConfig,
        name: &str,
    ) -> Result<Self, TransportError> {
        self.ipc = Some(ipc::Link::new(&run.host_relay(), cfg, name)?);
        self.host_relay = true;
        Ok(self)
    }

    /// Which carriers move `service` on this link: (iceoryx2, zenoh).
    fn carriers(&self, service: Service) -> (Option<&ipc::Link>, Option<&net::Net>) {
        // Beside a host relay, iceoryx2 carries the weights only, and zenoh all but them.
        let weights = service == Service::Weights;
        let on_host = ipc::carried(service) && (!self.host_relay || weights);
        let across = net::carried(service) && !(self.host_relay && weights);
        (
            self.ipc.as_ref().filter(|_| on_host),
            self.net.as_ref().filter(|_| across),
        )
    }

    /// A sender of `service`'s messages on every carrier of this link that carries it.
    pub fn sender(&self, service: Service) -> Result<Sender, TransportError> {
        let (ipc, net) = self.carriers(service);
        let ipc = ipc.map(|l| l.sender(service)).transpose()?;
        let net = net.map(|n| n.sender(service)).transpose()?;
        if ipc.is_none() && net.is_none() {
            return Err(not_carried(service));
        }
        Ok(Sender { service, ipc, net })
    }

    /// A receiver of `service`'s messages from every carrier of this link that carries it.
    pub fn receiver(&self, service: Service) -> Result<Receiver, TransportError> {
        let (ipc, net) = self.carriers(service);
        let ipc = ipc.map(|l| l.receiver(service)).transpose()?;
        let wakes = self.signal.as_ref().map(|(_, s, _)| s.clone());
        let net = net.map(|n| n.receiver(service, wakes)).transpose()?;
        if ipc.is_none() && net.is_none() {
            return Err(not_carried(service));
        }
        Ok(Receiver::of(ipc, net))
    }

    /// The event that senders to `role` notify (this host's processes only sleep on it).
    pub fn wake(&self, role: Role) -> Result<Wake, TransportError> {
        match &self.ipc {
            Some(l) => Ok(Wake(l.wake(role)?)),
            None => Err(TransportError::NotCarried {
                service: "wake",
                carrier: "zenoh",
            }),
        }
    }

    /// Answers `service`'s questions from other hosts with `handler`, given who asked
    /// (`Err(text)` refuses with that text); `None` on a link that reaches no other host.
    pub fn serve(
        &self,
        service: Service,
        handler: impl Fn(Origin, &[u8]) -> Result<Vec<u8>, String> + Send + Sync + 'static,
    ) -> Result<Option<Served>, TransportError> {
        self.net
            .as_ref()
            .map(|n| n.serve(service, handler))
            .transpose()
    }

    /// Relays the newest of `service`'s messages between this host and others
    /// ([`Relay::pump`] forwards). On the run's host (the replay), it offers this host's to
    /// the receivers of other hosts: each asks for a newer one than it holds and gets it at
    /// its own link's pace. On a remote host's relay ([`Link::with_host_relay`]), it asks
    /// for them once for the host and publishes each on it. `None` on a link that reaches
    /// no other host.
    pub fn relay(&self, service: Service) -> Result<Option<Relay>, TransportError> {
        let (Some(i), Some(n)) = (&self.ipc, &self.net) else {
            return Ok(None);
        };
        Ok(Some(match self.host_relay {
            false => Relay {
                from: Receiver::of(Some(i.receiver(service)?), None),
                to: Onward::Offer(n.offer(service)?),
            },
            true => Relay {
                from: Receiver::of(None, Some(n.receiver(service, None)?)),
                to: Onward::Host(Box::new(i.sender(service)?)),
            },
        }))
    }

    /// Asks the run a question; `Ok(None)` when nobody answered within `timeout` (the other
    /// side is not up, or the link is down), [`TransportError::Refused`] with the reason when
    /// it said no.
    pub fn ask(
        &self,
        service: Service,
        bytes: &[u8],
        timeout: Duration,
    ) -> Result<Option<Vec<u8>>, TransportError> {
        match &self.net {
            Some(n) => n.ask(service, bytes, timeout),
            None => Err(not_carried(service)),
        }
    }
}

impl Drop for Link {
    fn drop(&mut self) {
        if let Some((_, signal, closed)) = &self.signal {
            closed.store(true, Ordering::Relaxed);
            signal.raise();
        }
    }
}

fn not_carried(service: Service) -> TransportError {
    TransportError::NotCarried {
        service: service.name(),
        carrier: "this process's link",
    }
}

/// The thread that turns zenoh arrivals into `role`'s iceoryx2 wake event.
fn spawn_waker(
    run: &RunId,
    cfg: &TransportConfig,
    role: Role,
) -> Result<(Role, Arc<net::Signal>, Arc<AtomicBool>), TransportError> {
    let signal = net::Signal::new();
    let closed = Arc::new(AtomicBool::new(false));
    let (run, cfg) = (run.clone(), cfg.clone());
    let (s, c) = (signal.clone(), closed.clone());
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    std::thread::Builder::new()
        .name(format!("apex-wake-{}", role.name()))
        .spawn(move || {
            // iceoryx2 ports are not Send: this thread opens its own.
            let opened = ipc::Link::new(&run, &cfg, &format!("apex-{}-waker", role.name()))
                .and_then(|l| l.notifier(role).map(|n| (l, n)));
            let (_link, notifier) = match opened {
                Ok(v) => {
                    let _ = ready_tx.send(Ok(()));
                    v
                }
                Err(e) => {
                    let _ = ready_tx.send(Err(e));
                    return;
                }
            };
            while !c.load(Ordering::Relaxed) {
                if s.wait(Duration::from_millis(200))
                    && let Err(e) = notifier.notify()
                {
                    tracing::warn!(error = ?e, "wake notification failed");
                }
            }
        })
        .map_err(|e| TransportError::Ipc {
            what: "spawn the wake thread".into(),
            detail: e.to_string(),
        })?;
    match ready_rx.recv() {
        Ok(Ok(())) => Ok((role, signal, closed)),
        Ok(Err(e)) => Err(e),
        Err(_) => Err(TransportError::Ipc {
            what: "wake thread".into(),
            detail: "ended before opening its notifier".into(),
        }),
    }
}

/// The newest message of a service, relayed between hosts ([`Link::relay`]).
pub struct Relay {
    from: Receiver,
    to: Onward,
}

/// Where a relay forwards to.
enum Onward {
    /// Other hosts, who ask for it.
    Offer(net::NetOffer),
    /// This host's receivers, over iceoryx2 (boxed: an iceoryx2 port is large).
    Host(Box<ipc::Sender>),
}

impl Relay {
    /// Forwards the newest message that arrived since the last call, if it passes `check`
    /// (the bytes' own decoder: a relay spreads nothing its receivers would refuse); returns
    /// the bytes forwarded, 0 if none.
    pub fn pump(&self, check: impl Fn(&[u8]) -> bool) -> Result<usize, TransportError> {
        if let Onward::Host(s) = &self.to {
            // Receivers that connected since get the newest at once (the service's history).
            s.refresh()?;
        }
        let mut newest = None;
        self.from.drain(|b| newest = Some(b.to_vec()))?;
        let Some(b) = newest.filter(|b| check(b)) else {
            return Ok(0);
        };
        match &self.to {
            Onward::Offer(o) => o.set(&b),
            Onward::Host(s) => {
                s.send(&b)?;
            }
        }
        Ok(b.len())
    }

    /// This host's receivers connected now (0 for an offer to other hosts, who are not
    /// counted).
    pub fn receivers(&self) -> usize {
        match &self.to {
            Onward::Offer(_) => 0,
            Onward::Host(s) => s.receivers(),
        }
    }

    /// Messages sent to other hosts' askers so far, one per asker per message it got (0 for
    /// a host's relay, which asks).
    pub fn answered(&self) -> u64 {
        match &self.to {
            Onward::Offer(o) => o.answered(),
            Onward::Host(_) => 0,
        }
    }
}

pub struct Sender {
    service: Service,
    ipc: Option<ipc::Sender>,
    net: Option<net::NetSender>,
}

impl Sender {
    /// Waits until at least `n` receivers are connected on this host (or, for a link to
    /// another host only, until one is), so nothing sent after it is lost.
    pub fn wait_for_receivers(&self, n: usize, timeout: Duration) -> Result<(), TransportError> {
        if let Some(s) = &self.ipc {
            return s.wait_for_receivers(n, timeout);
        }
        let start = Instant::now();
        if let Some(s) = &self.net {
            while !s.matched()? {
                if start.elapsed() > timeout {
                    return Err(TransportError::NoReceiver {
                        service: self.service.name().to_string(),
                        waited_ms: start.elapsed().as_millis(),
                    });
                }
                std::thread::sleep(Duration::from_millis(20));
            }
        }
        Ok(())
    }

    /// Whether a message sent can be lost while its receiver lives: over zenoh (a link that
    /// goes down drops what is on it), not on this host (iceoryx2 queues it, or makes the
    /// sender wait for room).
    pub fn may_lose(&self) -> bool {
        self.net.is_some()
    }

    /// Connects receivers that appeared since the last send; a new receiver of a service
    /// with history (weights) gets the newest message now rather than at the next send.
    pub fn refresh(&self) -> Result<(), TransportError> {
        match &self.ipc {
            Some(s) => s.refresh(),
            None => Ok(()),
        }
    }

    /// Sends one message on every carrier; see the iceoryx2 side's re-send rule for
    /// messages that must not be lost.
    pub fn send(&self, bytes: &[u8]) -> Result<(), TransportError> {
        if let Some(s) = &self.net {
            s.send(bytes)?;
        }
        if let Some(s) = &self.ipc {
            s.send(bytes)?;
        }
        Ok(())
    }

    /// Sends once, without waiting for a receiver or for room in its queue: for a message
    /// that is only worth sending if it can go now (a repeat). Over zenoh, as [`Sender::send`].
    pub fn offer(&self, bytes: &[u8]) -> Result<(), TransportError> {
        if let Some(s) = &self.net {
            s.send(bytes)?;
        }
        if let Some(s) = &self.ipc {
            s.offer(bytes)?;
        }
        Ok(())
    }
}

pub struct Receiver {
    ipc: Option<ipc::Receiver>,
    net: Option<net::NetReceiver>,
    /// Which carrier [`Receiver::take_one`] reads first: they alternate, so a busy one
    /// cannot starve the other.
    net_first: std::cell::Cell<bool>,
}

impl Receiver {
    fn of(ipc: Option<ipc::Receiver>, net: Option<net::NetReceiver>) -> Self {
        Self {
            ipc,
            net,
            net_first: Default::default(),
        }
    }

    /// Hands every queued message to `f`, from this host (in place in shared memory) and
    /// from others; returns how many.
    pub fn drain(&self, mut f: impl FnMut(&[u8])) -> Result<usize, TransportError> {
        self.drain_from(|_, b| f(b))
    }

    /// [`Receiver::drain`], saying where each message came from.
    pub fn drain_from(&self, mut f: impl FnMut(Origin, &[u8])) -> Result<usize, TransportError> {
        let mut n = match &self.ipc {
            Some(r) => r.drain(&mut |b: &[u8]| f(Origin::Host, b))?,
            None => 0,
        };
        if let Some(r) = &self.net {
            while r.take_one(&mut f) {
                n += 1;
            }
        }
        Ok(n)
    }

    /// Messages from other hosts dropped because this receiver's queue was full (an actor
    /// past its window); their senders send them again.
    pub fn overflowed(&self) -> u64 {
        self.net.as_ref().map_or(0, |r| r.overflowed())
    }

    /// Hands at most one queued message to `f`; returns whether there was one.
    pub fn take_one(&self, f: impl FnOnce(&[u8])) -> Result<bool, TransportError> {
        self.take_one_from(|_, b| f(b))
    }

    /// [`Receiver::take_one`], saying where the message came from.
    pub fn take_one_from(&self, f: impl FnOnce(Origin, &[u8])) -> Result<bool, TransportError> {
        let mut f = Some(f);
        let mut call = |o: Origin, b: &[u8]| {
            if let Some(f) = f.take() {
                f(o, b)
            }
        };
        let net_first = self.net_first.replace(!self.net_first.get());
        let from_net = |call: &mut dyn FnMut(Origin, &[u8])| {
            self.net.as_ref().is_some_and(|r| r.take_one(call))
        };
        if net_first && from_net(&mut call) {
            return Ok(true);
        }
        if let Some(r) = &self.ipc
            && r.take_one(&mut |b: &[u8]| call(Origin::Host, b))?
        {
            return Ok(true);
        }
        Ok(!net_first && from_net(&mut call))
    }
}

/// Sleeps until a sender to this role notifies, or a timeout.
pub struct Wake(ipc::Wake);

impl Wake {
    /// Returns after the next notification (all pending ones are consumed) or `timeout`.
    pub fn wait(&self, timeout: Duration) -> Result<(), TransportError> {
        self.0.wait(timeout)
    }
}
