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

use crate::acl::{Fleet, named};
use crate::{Origin, TlsFiles, TransportConfig, TransportError};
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

/// The name a process of another host acts under on a plaintext link: there is no
/// certificate to tell one from another.
pub const INSECURE: &str = "insecure";

/// The services whose key expressions carry the sender's name ([`crate::acl::named`]): what an
/// actor sends and asks. Everything else is one key for the whole run.
fn keyed(service: Service) -> bool {
    matches!(
        service,
        Service::Transitions | Service::Control | Service::Join
    )
}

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
    (fleet, largest): (&Fleet, Option<usize>),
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
        settings.push(("access_control", crate::acl::config(run, fleet).to_string()));
        // A peer's message is reassembled up to this size, and dropped past it.
        if let Some(most) = largest {
            settings.push(("transport/link/rx/max_message_size", most.to_string()));
        }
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
            // A peer whose certificate expires is let go; a renewed one (the same name in the
            // same files) is read when its link opens again.
            ("transport/link/tls/close_link_on_expiration", "true".into()),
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
    /// Whose key expressions this side uses for what actors send: its own name (a client), or
    /// every name (`*`, the router).
    name: String,
}

/// The names that may act on the router of `cfg`: with TLS, `cfg.fleet` or the certificates
/// beside the CA's; without, anyone.
fn fleet(cfg: &TransportConfig) -> Result<Vec<String>, TransportError> {
    let Some(tls) = &cfg.tls else {
        return Ok(Vec::new());
    };
    if !cfg.fleet.is_empty() {
        return Ok(cfg.fleet.clone());
    }
    let dir = tls.ca.parent().unwrap_or(Path::new("."));
    let names = crate::certs::names_in(dir)?;
    if names.is_empty() {
        tracing::warn!(dir = %dir.display(), "no certificates beside the CA's and no transport.fleet: no actor of another host can act in this run");
    }
    Ok(names)
}

impl Net {
    pub(crate) fn open(
        run: &RunId,
        cfg: &TransportConfig,
        side: &Side,
    ) -> Result<Self, TransportError> {
        let (names, name) = match (side, &cfg.tls) {
            (Side::Listen(_), _) => (fleet(cfg)?, "*".to_string()),
            // An expired or unreadable certificate is refused here, with its reason.
            (Side::Connect(_), Some(tls)) => (Vec::new(), crate::certs::common_name(&tls.cert)?),
            (Side::Connect(_), None) => (Vec::new(), INSECURE.to_string()),
        };
        let who = match &cfg.tls {
            Some(_) => Fleet::Names(&names),
            None => Fleet::Anyone,
        };
        if let (Side::Listen(_), Fleet::Names(n)) = (side, &who) {
            tracing::info!(fleet = ?n, "the names that may act in this run from other hosts");
        }
        let limits = (&who, cfg.largest_message);
        let c = config(
            run,
            side,
            cfg.zenoh_config.as_deref(),
            cfg.tls.as_ref(),
            limits,
        )?;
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
            name,
        })
    }

    fn key(&self, service: Service) -> String {
        match keyed(service) {
            true => named(&self.run, service, &self.name),
            false => self.run.service(service),
        }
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
                match o.newest.is_some() && o.serial > have {
                    true => o.answer(query),
                    false => o.wait(query),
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
            queue: Mutex::new(Queued::default()),
            cap,
            // One sender's share: the window of half the actors the run takes, for a host
            // whose actors share a certificate; a quarter of the control queue.
            per_sender: match service {
                Service::Transitions => cap.div_ceil(2),
                _ => cap.div_ceil(4),
            },
            per_sender_bytes: PER_SENDER_BYTES,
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
            .callback(move |sample| {
                let name = keyed(service).then(|| sender_name(sample.key_expr().as_str()));
                into.push(sample.payload().clone(), name)
            })
            .wait()
            .map_err(net(format!("subscriber on {key}")))?;
        Ok(NetReceiver {
            inbox,
            _source: Source::Subscriber {
                _declared: subscriber,
            },
        })
    }

    /// Answers queries on `service` with `handler` (given the asker's name, [`Origin::Peer`]):
    /// `Ok(bytes)` is the reply, `Err(text)` a refusal the asker reads as
    /// [`TransportError::Refused`].
    pub(crate) fn serve(
        &self,
        service: Service,
        handler: impl Fn(Origin, &[u8]) -> Result<Vec<u8>, String> + Send + Sync + 'static,
    ) -> Result<Served, TransportError> {
        let key = self.key(service);
        let queryable = self
            .session
            .declare_queryable(key.clone())
            .callback(move |query| {
                let asked = query.payload().map(|p| p.to_bytes().into_owned());
                let name = sender_name(query.key_expr().as_str());
                let origin = match keyed(service) {
                    true => Origin::Peer(&name),
                    false => Origin::Router,
                };
                let _ = match handler(origin, asked.as_deref().unwrap_or(&[])) {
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

/// Answers on their way at most: each holds a thread while its asker's link takes it.
const ANSWERING_AT_MOST: usize = 64;
/// Questions waiting at most (for a newer message, or for an answering thread); past it the
/// oldest is let go (its asker asks again when it times out).
const WAITING_AT_MOST: usize = 1024;

/// What an offer holds: its newest message, numbered, the questions waiting for a newer
/// one than it or for a thread to answer, the answers on their way, and how many it sent.
struct Offered {
    serial: u64,
    newest: Option<ZBytes>,
    waiting: VecDeque<(std::time::Instant, zenoh::query::Query)>,
    answering: Arc<std::sync::atomic::AtomicUsize>,
    answered: u64,
}

impl Offered {
    /// Answers `query` with the newest message if a thread is free, else lets it wait.
    fn answer(&mut self, query: zenoh::query::Query) {
        let Some(bytes) = self.newest.clone() else {
            return self.wait(query);
        };
        if self.answering.load(Ordering::Relaxed) >= ANSWERING_AT_MOST {
            return self.wait(query);
        }
        self.answered += 1;
        answer(query, self.serial, bytes, self.answering.clone());
    }

    fn wait(&mut self, query: zenoh::query::Query) {
        while self
            .waiting
            .front()
            .is_some_and(|(asked, _)| asked.elapsed() >= ASK_NEWER)
            || self.waiting.len() >= WAITING_AT_MOST
        {
            self.waiting.pop_front();
        }
        self.waiting.push_back((std::time::Instant::now(), query));
    }
}

impl Default for Offered {
    /// Numbers start at the wall clock's microseconds, so a restarted replay's messages are
    /// newer than anything a receiver holds from the one before.
    fn default() -> Self {
        let now = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH);
        Self {
            serial: now.map_or(0, |d| d.as_micros() as u64),
            newest: None,
            waiting: VecDeque::new(),
            answering: Arc::default(),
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
        o.serial += 1;
        o.newest = Some(ZBytes::from(bytes.to_vec()));
        for (_, query) in std::mem::take(&mut o.waiting) {
            o.answer(query);
        }
    }

    /// Answers sent so far: one per asker (a remote actor, or a host's relay) per message it
    /// got.
    pub(crate) fn answered(&self) -> u64 {
        self.state.lock().map_or(0, |o| o.answered)
    }
}

/// Replies to `query` with message `serial` from a thread of its own, counted in
/// `answering` while it lasts: the reply waits for room on the asker's link (the asker's
/// question asks for blocking; a slow link holds only this thread), and says its serial in
/// the attachment for the asker's next question.
fn answer(
    query: zenoh::query::Query,
    serial: u64,
    bytes: ZBytes,
    answering: Arc<std::sync::atomic::AtomicUsize>,
) {
    answering.fetch_add(1, Ordering::Relaxed);
    let on_its_way = answering.clone();
    let spawned = std::thread::Builder::new()
        .name("apex-offer".into())
        .spawn(move || {
            let _ = query
                .reply(query.key_expr().clone(), bytes)
                .attachment(serial.to_le_bytes().to_vec())
                .wait();
            on_its_way.fetch_sub(1, Ordering::Relaxed);
        });
    if let Err(e) = spawned {
        answering.fetch_sub(1, Ordering::Relaxed);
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
                            inbox.push(sample.payload().clone(), None);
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

/// The sender's name in a key expression of [`named`]: its last chunk.
fn sender_name(key: &str) -> Arc<str> {
    key.rsplit_once('/').map_or(key, |(_, name)| name).into()
}

/// The most bytes one sender's messages may hold in a queue of the router: a flood of large
/// messages from one certificate waits at its own share (its messages past it are dropped,
/// counted), not at everyone's.
const PER_SENDER_BYTES: usize = 64 << 20;

/// An inbox's messages, each with its sender's name for a service whose keys carry it, and
/// what each sender holds of them (messages, bytes).
#[derive(Default)]
struct Queued {
    messages: VecDeque<(ZBytes, Option<Arc<str>>)>,
    held: std::collections::HashMap<Arc<str>, (usize, usize)>,
}

impl Queued {
    fn pop(&mut self) -> Option<(ZBytes, Option<Arc<str>>)> {
        let (bytes, name) = self.messages.pop_front()?;
        if let Some(n) = &name
            && let Some((count, held)) = self.held.get_mut(n)
        {
            (*count, *held) = (*count - 1, *held - bytes.len());
            if *count == 0 {
                self.held.remove(n);
            }
        }
        Some((bytes, name))
    }
}

struct Inbox {
    queue: Mutex<Queued>,
    cap: usize,
    /// What one sender's messages may take of it: a count and bytes.
    per_sender: usize,
    per_sender_bytes: usize,
    /// Full: drop the oldest (newest-wins data) or the arriving message (counted).
    overwrite: bool,
    overflowed: AtomicU64,
    wake: Option<Arc<Signal>>,
}

impl Inbox {
    fn push(&self, bytes: ZBytes, name: Option<Arc<str>>) {
        let Ok(mut q) = self.queue.lock() else { return };
        if let Some(n) = &name {
            let (count, held) = q.held.get(n).copied().unwrap_or_default();
            if count >= self.per_sender || held + bytes.len() > self.per_sender_bytes {
                self.overflowed.fetch_add(1, Ordering::Relaxed);
                return;
            }
        }
        if q.messages.len() >= self.cap {
            if !self.overwrite {
                self.overflowed.fetch_add(1, Ordering::Relaxed);
                return;
            }
            q.pop();
        }
        if let Some(n) = &name {
            let e = q.held.entry(n.clone()).or_default();
            (e.0, e.1) = (e.0 + 1, e.1 + bytes.len());
        }
        q.messages.push_back((bytes, name));
        drop(q);
        if let Some(w) = &self.wake {
            w.raise();
        }
    }

    fn pop(&self) -> Option<(ZBytes, Option<Arc<str>>)> {
        self.queue.lock().ok()?.pop()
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

    /// Hands at most one queued message to `f`, with where it came from; returns whether
    /// there was one.
    pub(crate) fn take_one(&self, f: &mut dyn FnMut(Origin, &[u8])) -> bool {
        match self.inbox.pop() {
            Some((z, name)) => {
                let origin = name.as_deref().map_or(Origin::Router, Origin::Peer);
                f(origin, &z.to_bytes());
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
    fn a_flooding_sender_fills_only_its_share_of_a_queue() {
        let inbox = Inbox {
            queue: Mutex::new(Queued::default()),
            cap: 8,
            per_sender: 4,
            per_sender_bytes: 1000,
            overwrite: false,
            overflowed: AtomicU64::new(0),
            wake: None,
        };
        let (flood, honest): (Arc<str>, Arc<str>) = ("robot-1".into(), "robot-2".into());
        for _ in 0..100 {
            inbox.push(ZBytes::from(vec![0u8; 10]), Some(flood.clone()));
        }
        // At its share (4 messages): the rest is dropped, counted, and the queue has room.
        assert_eq!(inbox.overflowed.load(Ordering::Relaxed), 96);
        for _ in 0..4 {
            inbox.push(ZBytes::from(vec![1u8; 10]), Some(honest.clone()));
        }
        let names = |inbox: &Inbox| {
            let mut n = Vec::new();
            while let Some((_, name)) = inbox.pop() {
                n.push(name.unwrap().to_string());
            }
            n
        };
        assert_eq!(names(&inbox).iter().filter(|n| *n == "robot-2").count(), 4);
        // Its share in bytes too: one message of 1,001 bytes is past it; taken ones free it.
        inbox.push(ZBytes::from(vec![0u8; 1001]), Some(flood.clone()));
        inbox.push(ZBytes::from(vec![0u8; 600]), Some(flood.clone()));
        inbox.push(ZBytes::from(vec![0u8; 600]), Some(flood.clone()));
        assert_eq!(inbox.overflowed.load(Ordering::Relaxed), 98);
        assert_eq!(names(&inbox).len(), 1);
        assert!(inbox.queue.lock().unwrap().held.is_empty());
    }

    #[test]
    fn the_deployed_learner_config_loads_and_apex_settings_win() {
        let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/zenoh/learner.json5");
        let side = Side::Listen(vec!["tcp/127.0.0.1:7447".into()]);
        let run = RunId::new("r").unwrap();
        let c = config(
            &run,
            &side,
            Some(&file),
            None,
            (&Fleet::Anyone, Some(1 << 21)),
        )
        .unwrap();
        let json = format!("{c}");
        assert!(json.contains("\"router\""), "{json}");
        assert!(json.contains("tcp/127.0.0.1:7447"), "{json}");
        assert!(json.contains("sends-0"), "{json}");
        assert!(json.contains("2097152"), "{json}");
        let missing = config(
            &run,
            &side,
            Some(Path::new("/nonexistent.json5")),
            None,
            (&Fleet::Anyone, None),
        )
        .unwrap_err();
        assert!(missing.to_string().contains("nonexistent"), "{missing}");
    }
}
