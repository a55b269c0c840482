//! zenoh: the carrier between hosts. The replay's process is a zenoh *router* listening on the
//! run's endpoints; the learner and remote actors are *clients* of it. Nothing is found by
//! scouting (multicast and gossip are off): on a lab or robot network a process connects only
//! where it is told. Shared memory is not compiled in (it lost stream tails with small pools).
//!
//! Key expressions are the services' names (`apex/<run>/<service>`), so two runs on one zenoh
//! network never exchange a message. Received messages go into a bounded in-process queue that
//! the role drains like an iceoryx2 subscriber. zenoh's receive task never waits on it: a
//! blocked receive task misses the link's keep-alives and zenoh closes the link after its
//! lease (and a sender blocked for 5 s closes it too). Back-pressure is the actors' window
//! instead ([`apex_proto::wire::Ack`]): an actor has at most `transition_queue` batches
//! unacknowledged, so the queue holds every actor's window, and a batch past it is dropped,
//! counted ([`NetReceiver::overflowed`]) and sent again by its actor.
//!
//! Weights are pulled, not pushed ([`NetOffer`]): a remote receiver asks for a newer snapshot
//! than the one it holds, the replay's process answers at once if it has one or as soon as
//! the learner publishes one (the question waits up to [`ASK_NEWER`]), and the answer travels
//! at that receiver's link's pace, from a thread of its own, within [`ANSWER_WITHIN`]. A
//! pushed 20 MB snapshot had 50 ms (zenoh's deadline for a message in fragments) to enter
//! each link's queue and never reached an actor behind a 50 Mbit/s link; a blocking push
//! would hold every other actor behind the slowest. Pulled, a slow actor gets fewer
//! versions, always the newest, and nobody waits on it; a restarted or reconnected actor gets
//! the current weights at once.

use crate::{TlsFiles, TransportConfig, TransportError};
use apex_proto::{RunId, Service};
use std::collections::VecDeque;
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;
use zenoh::bytes::ZBytes;
use zenoh::qos::{CongestionControl, Priority};
use zenoh::{Session, Wait};

fn net(what: impl Into<String>) -> impl FnOnce(zenoh::Error) -> TransportError {
    let what = what.into();
    move |e| TransportError::Net {
        what,
        detail: e.to_string(),
    }
}

/// Which side of the run's zenoh endpoint this process is.
#[derive(Clone, Debug)]
pub enum Side {
    /// Listens on these endpoints and routes between its clients (the replay).
    Listen(Vec<String>),
    /// Connects to these endpoints (a remote actor).
    Connect(Vec<String>),
}

/// How long a receiver's question for newer weights waits for them at the server.
pub const ASK_NEWER: Duration = Duration::from_secs(5);
/// How long a weights answer may take to reach its asker's link: 20 MB needs about 3 Mbit/s.
pub const ANSWER_WITHIN: Duration = Duration::from_secs(60);

/// The services that cross hosts; every other one stays on the host (iceoryx2).
pub(crate) fn carried(service: Service) -> bool {
    matches!(
        service,
        Service::Transitions
            | Service::Control
            | Service::Weights
            | Service::Stop
            | Service::Acks
            | Service::Join
    )
}

/// A zenoh session's config for `side`: the user's file (`transport.zenoh_config`: buffer
/// sizes, lease, later TLS) if any, then what apex needs set on top of it, everything else
/// off. `deploy/zenoh/learner.json5` shows every key apex sets and why.
pub(crate) fn config(
    run: &RunId,
    side: &Side,
    file: Option<&Path>,
    tls: Option<&TlsFiles>,
) -> Result<zenoh::Config, TransportError> {
    let mut c = match file {
        Some(path) => zenoh::Config::from_file(path).map_err(|e| TransportError::Net {
            what: format!("zenoh config {}", path.display()),
            detail: e.to_string(),
        })?,
        None => zenoh::Config::default(),
    };
    let json = |v: &[String]| serde_json::to_string(v).unwrap_or_default();
    let (mode, key, endpoints) = match side {
        Side::Listen(e) => ("router", "listen/endpoints", e),
        Side::Connect(e) => ("client", "connect/endpoints", e),
    };
    let mut settings = vec![
        ("mode", format!("{mode:?}")),
        (key, json(endpoints)),
        ("scouting/multicast/enabled", "false".into()),
        ("scouting/gossip/enabled", "false".into()),
        // A client whose router is not up yet keeps trying instead of failing to open: the
        // actor reports what it waits for while its join query goes unanswered.
        ("connect/exit_on_failure", "false".into()),
        ("connect/timeout_ms", "0".into()),
        ("transport/shared_memory/enabled", "false".into()),
        ("adminspace/enabled", "false".into()),
    ];
    if let Side::Listen(_) = side {
        settings.push(("access_control", crate::acl::config(run).to_string()));
        // zenoh gives a blocking message one deadline to enter the link's queue whole, all its
        // fragments (`zenoh-transport` `common/pipeline.rs`, `WaitTime`), and closes the link
        // past it: at its 5 s a 20 MB weights answer never reached an actor behind 12 Mbit/s.
        // The answers are the router's only blocking messages, each on a thread of its own.
        settings.push((
            "transport/link/tx/queue/congestion_control/block/wait_before_close",
            ANSWER_WITHIN.as_micros().to_string(),
        ));
    }
    if let Some(t) = tls {
        let path = |p: &Path| serde_json::to_string(&p.display().to_string()).unwrap_or_default();
        // Both sides present a certificate of the run's CA; the router also lists its own for
        // clients (the learner connects to it with the same files).
        settings.extend([
            ("transport/link/tls/root_ca_certificate", path(&t.ca)),
            ("transport/link/tls/listen_certificate", path(&t.cert)),
            ("transport/link/tls/listen_private_key", path(&t.key)),
            ("transport/link/tls/connect_certificate", path(&t.cert)),
            ("transport/link/tls/connect_private_key", path(&t.key)),
            ("transport/link/tls/enable_mtls", "true".into()),
        ]);
    }
    for (k, v) in settings {
        c.insert_json5(k, &v).map_err(|e| TransportError::Net {
            what: format!("zenoh config {k} = {v}"),
            detail: e.to_string(),
        })?;
    }
    Ok(c)
}

/// One process's zenoh session with the run.
pub(crate) struct Net {
    session: Session,
    run: RunId,
    cfg: TransportConfig,
}

impl Net {
    pub(crate) fn open(
        run: &RunId,
        cfg: &TransportConfig,
        side: &Side,
    ) -> Result<Self, TransportError> {
        let c = config(run, side, cfg.zenoh_config.as_deref(), cfg.tls.as_ref())?;
        // A certificate the router will never take is an error now, not retries for ever (the
        // handshake checks the router's name as zenoh does, unless the user's file said not to).
        if let (Side::Connect(endpoints), Some(tls)) = (side, &cfg.tls)
            && c.get_json("transport/link/tls/verify_name_on_connect")
                .map_or(true, |v| v.trim() != "false")
        {
            for e in endpoints.iter().filter(|e| crate::secured(e)) {
                crate::handshake::check(e, tls)?;
            }
        }
        let session = zenoh::open(c)
            .wait()
            .map_err(net(format!("open a zenoh session ({side:?})")))?;
        Ok(Self {
            session,
            run: run.clone(),
            cfg: cfg.clone(),
        })
    }

    fn key(&self, service: Service) -> String {
        self.run.service(service)
    }

    pub(crate) fn sender(&self, service: Service) -> Result<NetSender, TransportError> {
        let key = self.key(service);
        let publisher = self
            .session
            .declare_publisher(key.clone())
            // Transitions wait for a congested link (the actor's window bounds how long); all
            // else is dropped on one rather than stall its sender (the replay's loop sends the
            // acks): acks are cumulative, control repeated, the stop a courtesy to a link
            // that is up.
            .congestion_control(if service == Service::Transitions {
                CongestionControl::Block
            } else {
                CongestionControl::Drop
            })
            .priority(if service == Service::Transitions {
                Priority::Data
            } else {
                Priority::InteractiveHigh
            })
            .wait()
            .map_err(net(format!("publisher on {key}")))?;
        Ok(NetSender { key, publisher })
    }

    /// Offers the newest of `service`'s messages to the receivers of other hosts, who pull it
    /// ([`NetOffer::set`] replaces it).
    pub(crate) fn offer(&self, service: Service) -> Result<NetOffer, TransportError> {
        let key = self.key(service);
        let state = Arc::new(Mutex::new(Offered::default()));
        let held = state.clone();
        let queryable = self
            .session
            .declare_queryable(key.clone())
            .callback(move |query| {
                let have = query
                    .payload()
                    .and_then(|p| <[u8; 8]>::try_from(p.to_bytes().as_ref()).ok())
                    .map_or(0, u64::from_le_bytes);
                let Ok(mut o) = held.lock() else { return };
                match o.newest.clone() {
                    Some(bytes) if o.serial > have => {
                        o.answered += 1;
                        answer(query, o.serial, bytes);
                    }
                    _ => {
                        o.waiting.retain(|(asked, _)| asked.elapsed() < ASK_NEWER);
                        o.waiting.push((std::time::Instant::now(), query));
                    }
                }
            })
            .wait()
            .map_err(net(format!("queryable on {key}")))?;
        Ok(NetOffer {
            state,
            _queryable: queryable,
        })
    }

    pub(crate) fn receiver(
        &self,
        service: Service,
        wake: Option<Arc<Signal>>,
    ) -> Result<NetReceiver, TransportError> {
        let key = self.key(service);
        let (cap, overwrite) = match service {
            Service::Transitions => (
                self.cfg.transition_queue.max(1) * self.cfg.max_actors,
                false,
            ),
            Service::Weights | Service::Stop => (1, true),
            _ => (64, true),
        };
        let inbox = Arc::new(Inbox {
            queue: Mutex::new(VecDeque::new()),
            cap,
            overwrite,
            overflowed: AtomicU64::new(0),
            wake,
        });
        if service == Service::Weights {
            return Ok(NetReceiver {
                inbox: inbox.clone(),
                _source: Source::Pull {
                    _thread: pull(self.session.clone(), key, inbox)?,
                },
            });
        }
        let into = inbox.clone();
        let subscriber = self
            .session
            .declare_subscriber(key.clone())
            .callback(move |sample| into.push(sample.payload().clone()))
            .wait()
            .map_err(net(format!("subscriber on {key}")))?;
        Ok(NetReceiver {
            inbox,
            _source: Source::Subscriber {
                _declared: subscriber,
            },
        })
    }

    /// Answers queries on `service` with `handler`: `Ok(bytes)` is the reply, `Err(text)` a
    /// refusal the asker reads as [`TransportError::Refused`].
    pub(crate) fn serve(
        &self,
        service: Service,
        handler: impl Fn(&[u8]) -> Result<Vec<u8>, String> + Send + Sync + 'static,
    ) -> Result<Served, TransportError> {
        let key = self.key(service);
        let queryable = self
            .session
            .declare_queryable(key.clone())
            .callback(move |query| {
                let asked = query.payload().map(|p| p.to_bytes().into_owned());
                let _ = match handler(asked.as_deref().unwrap_or(&[])) {
                    Ok(bytes) => query.reply(query.key_expr().clone(), bytes).wait(),
                    Err(text) => query.reply_err(text).wait(),
                };
            })
            .wait()
            .map_err(net(format!("queryable on {key}")))?;
        Ok(Served {
            _queryable: queryable,
        })
    }

    /// Asks `service`'s server; `None` when nobody answered within `timeout`.
    pub(crate) fn ask(
        &self,
        service: Service,
        bytes: &[u8],
        timeout: Duration,
    ) -> Result<Option<Vec<u8>>, TransportError> {
        let key = self.key(service);
        let replies = self
            .session
            .get(key.clone())
            .payload(bytes.to_vec())
            .timeout(timeout)
            .wait()
            .map_err(net(format!("query {key}")))?;
        match replies.recv() {
            Ok(reply) => match reply.into_result() {
                Ok(sample) => Ok(Some(sample.payload().to_bytes().into_owned())),
                Err(e) => Err(TransportError::Refused(
                    e.payload()
                        .try_to_string()
                        .map(|s| s.into_owned())
                        .unwrap_or_else(|_| {
                            format!("refused with a {}-byte non-text reason", e.payload().len())
                        }),
                )),
            },
            // The channel closes when the query times out without a reply.
            Err(_) => Ok(None),
        }
    }
}

pub(crate) struct NetSender {
    key: String,
    publisher: zenoh::pubsub::Publisher<'static>,
}

impl NetSender {
    /// Whether any subscriber matches (zenoh does not count them).
    pub(crate) fn matched(&self) -> Result<bool, TransportError> {
        self.publisher
            .matching_status()
            .wait()
            .map(|s| s.matching())
            .map_err(net(format!("matching status of {}", self.key)))
    }

    pub(crate) fn send(&self, bytes: &[u8]) -> Result<(), TransportError> {
        self.publisher
            .put(ZBytes::from(bytes.to_vec()))
            .wait()
            .map_err(net(format!("put on {}", self.key)))
    }
}

/// What an offer holds: its newest message, numbered, the questions waiting for a newer
/// one than it, and how many answers it sent.
struct Offered {
    serial: u64,
    newest: Option<ZBytes>,
    waiting: Vec<(std::time::Instant, zenoh::query::Query)>,
    answered: u64,
}

impl Default for Offered {
    /// Numbers start at the wall clock's microseconds, so a restarted replay's messages are
    /// newer than anything a receiver holds from the one before.
    fn default() -> Self {
        let now = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH);
        Self {
            serial: now.map_or(0, |d| d.as_micros() as u64),
            newest: None,
            waiting: Vec::new(),
            answered: 0,
        }
    }
}

/// The newest of a service's messages, offered to other hosts' receivers ([`Net::offer`]).
pub(crate) struct NetOffer {
    state: Arc<Mutex<Offered>>,
    _queryable: zenoh::query::Queryable<()>,
}

impl NetOffer {
    /// Replaces the offered message and answers every receiver waiting for it.
    pub(crate) fn set(&self, bytes: &[u8]) {
        let Ok(mut o) = self.state.lock() else { return };
        let z = ZBytes::from(bytes.to_vec());
        o.serial += 1;
        o.newest = Some(z.clone());
        let serial = o.serial;
        o.answered += o.waiting.len() as u64;
        for (_, query) in o.waiting.drain(..) {
            answer(query, serial, z.clone());
        }
    }

    /// Answers sent so far: one per asker (a remote actor, or a host's relay) per message it
    /// got.
    pub(crate) fn answered(&self) -> u64 {
        self.state.lock().map_or(0, |o| o.answered)
    }
}

/// Replies to `query` with message `serial` from a thread of its own: the reply waits for
/// room on the asker's link (the asker's question asks for blocking; a slow link holds only
/// this thread), and says its serial in the attachment for the asker's next question.
fn answer(query: zenoh::query::Query, serial: u64, bytes: ZBytes) {
    let spawned = std::thread::Builder::new()
        .name("apex-offer".into())
        .spawn(move || {
            let _ = query
                .reply(query.key_expr().clone(), bytes)
                .attachment(serial.to_le_bytes().to_vec())
                .wait();
        });
    if let Err(e) = spawned {
        tracing::warn!(error = %e, "could not answer a weights question");
    }
}

/// Asks `key`'s offer for a newer message than the last one received, again and again, and
/// queues each answer in `inbox`; stops when the returned flag is set.
fn pull(session: Session, key: String, inbox: Arc<Inbox>) -> Result<Puller, TransportError> {
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let stopped = stop.clone();
    std::thread::Builder::new()
        .name("apex-pull".into())
        .spawn(move || {
            let mut have = 0u64;
            while !stopped.load(Ordering::Relaxed) {
                let asked = std::time::Instant::now();
                let replies = session
                    .get(key.as_str())
                    .payload(have.to_le_bytes().to_vec())
                    .consolidation(zenoh::query::ConsolidationMode::None)
                    // The answer waits for room on this link instead of being dropped.
                    .congestion_control(CongestionControl::Block)
                    // The answer may be 20 MB on a slow link: time to arrive after the wait.
                    .timeout(ASK_NEWER + ANSWER_WITHIN)
                    .wait();
                if let Ok(replies) = replies {
                    while let Ok(reply) = replies.recv() {
                        let Ok(sample) = reply.result() else { continue };
                        let serial = sample
                            .attachment()
                            .and_then(|a| <[u8; 8]>::try_from(a.to_bytes().as_ref()).ok())
                            .map(u64::from_le_bytes);
                        if let Some(serial) = serial.filter(|&s| s > have) {
                            have = serial;
                            inbox.push(sample.payload().clone());
                        }
                    }
                }
                // Nobody there (the run not up, the link down): ask again, not in a loop.
                if asked.elapsed() < Duration::from_millis(100) {
                    std::thread::sleep(Duration::from_millis(500));
                }
            }
        })
        .map_err(|e| TransportError::Net {
            what: format!("spawn the puller of {}", "weights"),
            detail: e.to_string(),
        })?;
    Ok(Puller(stop))
}

/// Stops its puller thread when dropped (after the question in flight).
struct Puller(Arc<std::sync::atomic::AtomicBool>);

impl Drop for Puller {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Relaxed);
    }
}

/// What feeds a receiver's inbox.
enum Source {
    Subscriber {
        _declared: zenoh::pubsub::Subscriber<()>,
    },
    Pull {
        _thread: Puller,
    },
}

/// Keeps a queryable declared.
pub struct Served {
    _queryable: zenoh::query::Queryable<()>,
}

/// A wake-up for a role that sleeps on its iceoryx2 event: set from zenoh's threads, turned
/// into an iceoryx2 notification by a thread of its own (iceoryx2 ports are not `Send`).
pub(crate) struct Signal {
    set: Mutex<bool>,
    cv: Condvar,
}

impl Signal {
    pub(crate) fn new() -> Arc<Self> {
        Arc::new(Self {
            set: Mutex::new(false),
            cv: Condvar::new(),
        })
    }

    pub(crate) fn raise(&self) {
        if let Ok(mut s) = self.set.lock() {
            *s = true;
            self.cv.notify_one();
        }
    }

    /// Waits until raised (and lowers it) or `timeout`; returns whether it was raised.
    pub(crate) fn wait(&self, timeout: Duration) -> bool {
        let Ok(guard) = self.set.lock() else {
            return false;
        };
        match self.cv.wait_timeout_while(guard, timeout, |s| !*s) {
            Ok((mut s, _)) => std::mem::replace(&mut *s, false),
            Err(_) => false,
        }
    }
}

struct Inbox {
    queue: Mutex<VecDeque<ZBytes>>,
    cap: usize,
    /// Full: drop the oldest (newest-wins data) or the arriving message (counted).
    overwrite: bool,
    overflowed: AtomicU64,
    wake: Option<Arc<Signal>>,
}

impl Inbox {
    fn push(&self, bytes: ZBytes) {
        let Ok(mut q) = self.queue.lock() else { return };
        if q.len() >= self.cap {
            if !self.overwrite {
                self.overflowed.fetch_add(1, Ordering::Relaxed);
                return;
            }
            q.pop_front();
        }
        q.push_back(bytes);
        drop(q);
        if let Some(w) = &self.wake {
            w.raise();
        }
    }

    fn pop(&self) -> Option<ZBytes> {
        self.queue.lock().ok()?.pop_front()
    }
}

pub(crate) struct NetReceiver {
    inbox: Arc<Inbox>,
    _source: Source,
}

impl NetReceiver {
    /// Messages dropped so far because the queue was full (their senders send them again).
    pub(crate) fn overflowed(&self) -> u64 {
        self.inbox.overflowed.load(Ordering::Relaxed)
    }

    /// Hands at most one queued message to `f`; returns whether there was one.
    pub(crate) fn take_one(&self, f: &mut dyn FnMut(&[u8])) -> bool {
        match self.inbox.pop() {
            Some(z) => {
                f(&z.to_bytes());
                true
            }
            None => false,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_deployed_learner_config_loads_and_apex_settings_win() {
        let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/zenoh/learner.json5");
        let side = Side::Listen(vec!["tcp/127.0.0.1:7447".into()]);
        let run = RunId::new("r").unwrap();
        let c = config(&run, &side, Some(&file), None).unwrap();
        let json = format!("{c}");
        assert!(json.contains("\"router\""), "{json}");
        assert!(json.contains("tcp/127.0.0.1:7447"), "{json}");
        assert!(json.contains("remote-sends"), "{json}");
        let missing = config(&run, &side, Some(Path::new("/nonexistent.json5")), None).unwrap_err();
        assert!(missing.to_string().contains("nonexistent"), "{missing}");
    }
}
