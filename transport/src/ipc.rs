use crate::{TransportConfig, TransportError, ipc_err};
use apex_proto::wire::Role;
use apex_proto::{RunId, Service};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::port::{BackpressureAction, BackpressureInfo, ReceiveError};
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::service::port_factory::event::PortFactory as EventFactory;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use std::cell::RefCell;
use std::collections::VecDeque;
use std::time::{Duration, Instant};

type Ipc = ipc::Service;
type BytesFactory = PubSubFactory<Ipc, [u8], ()>;

/// Limits of one service, from the run's [`TransportConfig`].
struct Qos {
    publishers: usize,
    subscribers: usize,
    /// Messages queued per publisher–subscriber connection.
    buffer: usize,
    /// Newest messages a late subscriber receives on connecting.
    history: usize,
    /// Full queue: overwrite the oldest message (newest-wins data) or make the sender wait.
    overwrite: bool,
    /// Role woken after each message, if any.
    wakes: Option<Role>,
}

fn qos(service: Service, c: &TransportConfig) -> Qos {
    let q = |publishers, subscribers, buffer, history, overwrite, wakes| Qos {
        publishers,
        subscribers,
        buffer,
        history,
        overwrite,
        wakes,
    };
    // "+ 2" leaves room for a tool (a test, `apex bench`) beside the run's own processes.
    match service {
        Service::Transitions => q(
            c.max_actors + 2,
            2,
            c.transition_queue,
            0,
            false,
            Some(Role::Replay),
        ),
        // Actors only ever want the newest weights: a one-deep queue that the learner
        // overwrites, and a history of one so a restarted actor gets them on connecting.
        Service::Weights => q(2, c.max_actors + 2, 1, 1, true, None),
        Service::Priorities => q(2, 2, c.priority_queue, 0, false, Some(Role::Replay)),
        Service::SampleRequest => q(2, 2, 16, 0, false, Some(Role::Replay)),
        Service::SampleReply => q(2, 2, c.sample_queue, 0, false, Some(Role::Learner)),
        // Hellos and heartbeats must never block an actor; a lost heartbeat is harmless.
        Service::Control => q(c.max_actors + 4, 2, 64, 0, true, Some(Role::Replay)),
        // Newest only, like weights: a watcher reads where the run stands, not its history.
        Service::Progress => q(2, 4, 1, 1, true, None),
        // The same for the replay's status; its history tells a (re)started learner at once.
        Service::ReplayStatus => q(2, 4, 1, 1, true, None),
        // Events for the output: a slow watcher loses the oldest, never slows the replay.
        Service::Actors => q(2, 4, 64, 0, true, None),
        // One message at the run's end; none kept for later (a resumed run reuses the names).
        Service::Stop => q(2, c.max_actors + 2, 1, 0, true, None),
        // Cumulative: a lost ack is covered by the next one.
        Service::Acks => q(2, c.max_actors + 2, 16, 0, true, None),
        // Few and each awaited: queued, never overwritten.
        Service::EvalReports => q(2, 2, 16, 0, false, Some(Role::Learner)),
        Service::Join => unreachable!("not carried by iceoryx2 (see `carried`)"),
    }
}

/// The services iceoryx2 carries: all but questions with answers (zenoh queries), which only
/// processes of other hosts ask; this host's processes read the run directory instead.
pub(crate) fn carried(service: Service) -> bool {
    service != Service::Join
}

/// One process's attachment to a run's services.
pub struct Link {
    node: Node<Ipc>,
    run: RunId,
    cfg: TransportConfig,
}

impl Link {
    /// Joins the run as `name` (shown by iceoryx2's tools). Creating the node removes what
    /// processes of this host that died without cleaning up left behind (iceoryx2's default
    /// `cleanup_dead_nodes_on_creation`): a replay restarted after a kill -9 takes the dead
    /// one's place in every service before it opens them.
    pub fn new(run: &RunId, cfg: &TransportConfig, name: &str) -> Result<Self, TransportError> {
        // iceoryx2 logs to the console on its own; only its errors, unless IOX2_LOG_LEVEL says
        // otherwise (its warning that no config file exists is expected here: we pass limits).
        set_log_level_from_env_or(LogLevel::Error);
        let node_name = NodeName::new(name).map_err(|e| ipc_err("node name")(&e))?;
        let node = NodeBuilder::new()
            .name(&node_name)
            // Signals are the binaries' business (clean shutdown with a final checkpoint).
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Ipc>()
            .map_err(|e| ipc_err("create node")(&e))?;
        Ok(Self {
            node,
            run: run.clone(),
            cfg: cfg.clone(),
        })
    }

    fn service_name(name: &str) -> Result<ServiceName, TransportError> {
        ServiceName::new(name).map_err(|e| ipc_err(format!("service name {name}"))(&e))
    }

    fn pubsub(&self, service: Service) -> Result<(BytesFactory, Qos), TransportError> {
        if !carried(service) {
            return Err(TransportError::NotCarried {
                service: service.name(),
                carrier: "iceoryx2",
            });
        }
        let q = qos(service, &self.cfg);
        let name = Self::service_name(&self.run.service(service))?;
        let factory = self
            .node
            .service_builder(&name)
            .publish_subscribe::<[u8]>()
            .max_publishers(q.publishers)
            .max_subscribers(q.subscribers)
            .max_nodes(self.cfg.max_actors + 8)
            .subscriber_max_buffer_size(q.buffer)
            .subscriber_max_borrowed_samples(BORROWED)
            .history_size(q.history)
            .enable_safe_overflow(q.overwrite)
            .open_or_create()
            .map_err(|e| ipc_err(format!("open {}", service.name()))(&e))?;
        Ok((factory, q))
    }

    fn event(&self, role: Role) -> Result<EventFactory<Ipc>, TransportError> {
        let name = Self::service_name(&self.run.wake(role))?;
        self.node
            .service_builder(&name)
            .event()
            .max_notifiers(self.cfg.max_actors + 8)
            .max_listeners(4)
            .max_nodes(self.cfg.max_actors + 8)
            .open_or_create()
            .map_err(|e| ipc_err(format!("open wake-{}", role.name()))(&e))
    }

    /// A sender of `service`'s messages.
    pub fn sender(&self, service: Service) -> Result<Sender, TransportError> {
        let (factory, q) = self.pubsub(service)?;
        let strategy = if q.overwrite {
            BackpressureStrategy::DiscardData
        } else {
            BackpressureStrategy::RetryUntilDelivered
        };
        let publisher = factory
            .publisher_builder()
            .initial_max_slice_len(4096)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .backpressure_strategy(strategy)
            // A full queue is waited on for a moment only: the queue may be a dead receiver's
            // (a replay killed with -9 stays in the service until the next process of this
            // host starts), which would hold the sender for good. What was not delivered to
            // anyone is offered again by `send`.
            .set_backpressure_handler(|info: &BackpressureInfo| {
                match info.elapsed_time < FULL_QUEUE_WAIT {
                    true => BackpressureAction::Retry,
                    false => BackpressureAction::DiscardData,
                }
            })
            .create()
            .map_err(|e| ipc_err(format!("publisher on {}", service.name()))(&e))?;
        let notifier = match q.wakes {
            Some(role) => Some(self.notifier(role)?),
            None => None,
        };
        Ok(Sender {
            service,
            factory,
            publisher,
            notifier,
            overwrite: q.overwrite,
        })
    }

    /// A receiver of `service`'s messages.
    pub fn receiver(&self, service: Service) -> Result<Receiver, TransportError> {
        let (factory, q) = self.pubsub(service)?;
        let subscriber = factory
            .subscriber_builder()
            .buffer_size(q.buffer)
            .history_request(q.history)
            .create()
            .map_err(|e| ipc_err(format!("subscriber on {}", service.name()))(&e))?;
        Ok(Receiver {
            held: RefCell::new(VecDeque::with_capacity(2 * BORROWED)),
            service,
            subscriber,
        })
    }

    /// A notifier of `role`'s wake event, for a thread that has no sender of its own.
    pub fn notifier(&self, role: Role) -> Result<Notifier<Ipc>, TransportError> {
        self.event(role)?
            .notifier_builder()
            .create()
            .map_err(|e| ipc_err("notifier")(&e))
    }

    /// The event that senders to `role` notify.
    pub fn wake(&self, role: Role) -> Result<Wake, TransportError> {
        let listener = self
            .event(role)?
            .listener_builder()
            .create()
            .map_err(|e| ipc_err("listener")(&e))?;
        Ok(Wake { listener })
    }
}

pub struct Sender {
    service: Service,
    factory: BytesFactory,
    publisher: Publisher<Ipc, [u8], ()>,
    notifier: Option<Notifier<Ipc>>,
    overwrite: bool,
}

impl Sender {
    /// Receivers connected now.
    pub fn receivers(&self) -> usize {
        self.factory.dynamic_config().number_of_subscribers()
    }

    /// Waits until at least `n` receivers are connected, so nothing sent after it is lost.
    pub fn wait_for_receivers(&self, n: usize, timeout: Duration) -> Result<(), TransportError> {
        let start = Instant::now();
        while self.receivers() < n {
            if start.elapsed() > timeout {
                return Err(TransportError::NoReceiver {
                    service: self.service.name().to_string(),
                    waited_ms: start.elapsed().as_millis(),
                });
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        self.refresh()
    }

    /// Connects receivers that appeared since the last send; a new receiver of a service
    /// with history (weights) gets the newest message now rather than at the next send.
    pub fn refresh(&self) -> Result<(), TransportError> {
        self.publisher
            .update_connections()
            .map_err(|e| ipc_err("update connections")(&e))
    }

    /// Sends one message (copied once, into shared memory) and wakes its receiver; returns
    /// how many receivers got it. On a queue that must not lose data, a message no receiver
    /// took is sent again until one does: iceoryx2 refuses delivery while the receiver has not
    /// yet completed its side of a new connection (it does so on its next receive), which
    /// would otherwise drop the first batches of every actor. Gives up with
    /// [`TransportError::NoReceiver`] after `RESEND_TIMEOUT`.
    pub fn send(&self, bytes: &[u8]) -> Result<usize, TransportError> {
        let start = Instant::now();
        loop {
            let delivered = self.offer(bytes)?;
            if delivered > 0 || self.overwrite {
                return Ok(delivered);
            }
            if start.elapsed() > RESEND_TIMEOUT {
                return Err(TransportError::NoReceiver {
                    service: self.service.name().to_string(),
                    waited_ms: start.elapsed().as_millis(),
                });
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    /// Sends one message once, and wakes its receiver; returns how many receivers took it
    /// (0: none is there, or its queue is full).
    pub fn offer(&self, bytes: &[u8]) -> Result<usize, TransportError> {
        let sample = self.publisher.loan_slice_uninit(bytes.len()).map_err(|e| {
            ipc_err(format!(
                "loan {} bytes on {}",
                bytes.len(),
                self.service.name()
            ))(&e)
        })?;
        let delivered = sample
            .write_from_slice(bytes)
            .send()
            .map_err(|e| ipc_err(format!("send on {}", self.service.name()))(&e))?;
        if let Some(n) = &self.notifier {
            n.notify().map_err(|e| ipc_err("notify")(&e))?;
        }
        Ok(delivered)
    }
}

/// Messages a receiver holds of each sender: iceoryx2's limit of borrowed samples per
/// connection, which each sender's shared memory has room for.
const BORROWED: usize = 2;
/// How long a message that must not be lost is re-sent while no receiver takes it.
const RESEND_TIMEOUT: Duration = Duration::from_secs(10);
/// How long one delivery waits for room in a receiver's full queue before that receiver is
/// skipped (the message is then offered again while no receiver took it).
const FULL_QUEUE_WAIT: Duration = Duration::from_millis(20);

pub struct Receiver {
    /// Messages received but not yet handed out, oldest first, at most `BORROWED` of each
    /// sender (see [`Receiver::take_one`]). Declared first: dropped before the subscriber.
    held: RefCell<VecDeque<Sample<Ipc, [u8], ()>>>,
    service: Service,
    subscriber: Subscriber<Ipc, [u8], ()>,
}

impl Receiver {
    /// Hands every queued message to `f`, in place in shared memory; returns how many.
    pub fn drain(&self, mut f: impl FnMut(&[u8])) -> Result<usize, TransportError> {
        let mut n = 0;
        while self.take_one(&mut f)? {
            n += 1;
        }
        Ok(n)
    }

    /// Hands at most one queued message to `f`, each sender's in turn; returns whether there
    /// was one. iceoryx2 serves the first of its connections that has data, so a receiver that
    /// takes fewer messages than arrive (a replay its rate limiter throttles) would only ever
    /// read its first sender and leave the others blocked on full queues. Instead every
    /// sender's next messages are received and held (iceoryx2 skips a connection with
    /// `BORROWED` held) and handed out oldest first: one sender's order is kept, and no sender
    /// waits behind more than `BORROWED` messages of each other one.
    pub fn take_one(&self, f: impl FnOnce(&[u8])) -> Result<bool, TransportError> {
        let mut held = self.held.borrow_mut();
        while let Some(sample) = self.receive()? {
            held.push_back(sample);
        }
        match held.pop_front() {
            Some(sample) => {
                f(sample.payload());
                Ok(true)
            }
            None => Ok(false),
        }
    }

    fn receive(&self) -> Result<Option<Sample<Ipc, [u8], ()>>, TransportError> {
        match self.subscriber.receive() {
            Ok(sample) => Ok(sample),
            // Every sender that has data has `BORROWED` messages held already.
            Err(ReceiveError::ExceedsMaxBorrows) => Ok(None),
            Err(e) => Err(ipc_err(format!("receive on {}", self.service.name()))(&e)),
        }
    }
}

/// Sleeps until a sender to this role notifies, or a timeout.
pub struct Wake {
    listener: Listener<Ipc>,
}

impl Wake {
    /// Returns after the next notification (all pending ones are consumed) or `timeout`.
    pub fn wait(&self, timeout: Duration) -> Result<(), TransportError> {
        match self.listener.timed_wait(|_| {}, timeout) {
            Ok(_) => Ok(()),
            // A signal (Ctrl-C) cut the sleep short: the caller's stop flag decides what next.
            Err(iceoryx2::port::listener::ListenerWaitError::InterruptSignal) => Ok(()),
            Err(e) => Err(ipc_err("wait")(&e)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(tag: &str) -> RunId {
        RunId::new(&format!("t{}-{tag}", std::process::id())).unwrap()
    }

    /// A run whose transition queues hold 4 batches, and its replay's side: the link and its
    /// receiver of transitions.
    fn short_queues(tag: &str) -> (RunId, TransportConfig, Link, Receiver) {
        let run = run(tag);
        let cfg = TransportConfig {
            transition_queue: 4,
            ..Default::default()
        };
        let replay = Link::new(&run, &cfg, "replay").unwrap();
        let rx = replay.receiver(Service::Transitions).unwrap();
        (run, cfg, replay, rx)
    }

    #[test]
    fn batches_arrive_in_order_and_none_is_lost() {
        let (run, cfg, replay, rx) = short_queues("order");
        let wake = replay.wake(Role::Replay).unwrap();
        let sender = std::thread::spawn(move || {
            // Ports are not Send: the actor's side lives on its thread, as in its own process.
            let actor = Link::new(&run, &cfg, "actor").unwrap();
            let tx = actor.sender(Service::Transitions).unwrap();
            tx.wait_for_receivers(1, Duration::from_secs(5)).unwrap();
            // More than the queue holds: the sender must wait for the receiver, not drop.
            for i in 0u32..200 {
                tx.send(&i.to_le_bytes().repeat(1 + i as usize % 50))
                    .unwrap();
            }
        });
        let mut got = Vec::new();
        let deadline = Instant::now() + Duration::from_secs(20);
        while got.len() < 200 && Instant::now() < deadline {
            wake.wait(Duration::from_millis(50)).unwrap();
            rx.drain(|b| got.push(u32::from_le_bytes([b[0], b[1], b[2], b[3]])))
                .unwrap();
        }
        sender.join().unwrap();
        assert_eq!(got, (0..200).collect::<Vec<_>>());
    }

    #[test]
    fn a_receiver_that_takes_less_than_arrives_takes_from_every_sender_in_turn() {
        use std::sync::Arc;
        use std::sync::atomic::{AtomicU32, Ordering};
        let (run, cfg, _replay, rx) = short_queues("fair");
        const EACH: u32 = 60;
        let sent: Arc<[AtomicU32; 2]> = Arc::new([AtomicU32::new(0), AtomicU32::new(0)]);
        let senders: Vec<_> = (0u32..2)
            .map(|id| {
                let (run, cfg, sent) = (run.clone(), cfg.clone(), sent.clone());
                std::thread::spawn(move || {
                    let actor = Link::new(&run, &cfg, &format!("actor-{id}")).unwrap();
                    let tx = actor.sender(Service::Transitions).unwrap();
                    tx.wait_for_receivers(1, Duration::from_secs(5)).unwrap();
                    for i in 0..EACH {
                        tx.send(&[id, i].map(u32::to_le_bytes).concat()).unwrap();
                        sent[id as usize].fetch_add(1, Ordering::Relaxed);
                    }
                })
            })
            .collect();
        // Both senders block on full queues (each has sent what its queue holds); then one
        // message every 2 ms, far fewer than they could send (a throttled replay).
        let full = Instant::now() + Duration::from_secs(20);
        while sent.iter().any(|n| n.load(Ordering::Relaxed) < 4) {
            assert!(
                Instant::now() < full,
                "the senders did not fill their queues"
            );
            std::thread::sleep(Duration::from_millis(1));
        }
        let mut got: Vec<(u32, u32)> = Vec::new();
        let deadline = Instant::now() + Duration::from_secs(20);
        while got.len() < 2 * EACH as usize && Instant::now() < deadline {
            rx.take_one(|b| {
                let word = |k: usize| u32::from_le_bytes(b[4 * k..4 * k + 4].try_into().unwrap());
                got.push((word(0), word(1)));
            })
            .unwrap();
            std::thread::sleep(Duration::from_millis(2));
        }
        for s in senders {
            s.join().unwrap();
        }
        let of = |id| {
            got.iter()
                .filter(|m| m.0 == id)
                .map(|m| m.1)
                .collect::<Vec<_>>()
        };
        assert_eq!((of(0), of(1)), ((0..EACH).collect(), (0..EACH).collect()));
        let first_half = &got[..EACH as usize];
        for id in 0..2 {
            let n = first_half.iter().filter(|m| m.0 == id).count();
            assert!(n >= EACH as usize / 3, "sender {id}: {n} of {first_half:?}");
        }
    }

    #[test]
    fn weights_subscribers_see_only_the_newest() {
        let run = run("weights");
        let cfg = TransportConfig::default();
        let learner = Link::new(&run, &cfg, "learner").unwrap();
        let actor = Link::new(&run, &cfg, "actor").unwrap();
        let tx = learner.sender(Service::Weights).unwrap();
        let early = actor.receiver(Service::Weights).unwrap();
        tx.wait_for_receivers(1, Duration::from_secs(5)).unwrap();
        assert_eq!(
            early.drain(|_| {}).unwrap(),
            0,
            "connects the receiving side"
        );
        for v in 1u8..=5 {
            tx.send(&[v; 1000]).unwrap();
        }
        let mut seen = Vec::new();
        early.drain(|b| seen.push(b[0])).unwrap();
        assert_eq!(
            seen,
            vec![5],
            "a one-deep overwriting queue keeps the newest"
        );
        // A subscriber that connects later (a restarted actor) gets the newest at once.
        let late = actor.receiver(Service::Weights).unwrap();
        let mut seen = Vec::new();
        let deadline = Instant::now() + Duration::from_secs(5);
        while seen.is_empty() && Instant::now() < deadline {
            tx.refresh().unwrap();
            late.drain(|b| seen.push(b[0])).unwrap();
            std::thread::sleep(Duration::from_millis(5));
        }
        assert_eq!(seen, vec![5]);
    }

    #[test]
    fn waiting_for_a_receiver_that_never_comes_times_out() {
        let run = run("nobody");
        let link = Link::new(&run, &TransportConfig::default(), "actor").unwrap();
        let tx = link.sender(Service::Transitions).unwrap();
        let err = tx
            .wait_for_receivers(1, Duration::from_millis(50))
            .unwrap_err();
        assert!(err.to_string().contains("transitions"), "{err}");
    }
}
