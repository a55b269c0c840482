//! An actor's end of an env server on this host (`apexrl.serve`, see `python/apexrl`), over
//! iceoryx2: bytes out, bytes back; what they mean is [`apex_proto::env_protocol`]'s.
//!
//! A server of env `NAME` creates a request-response service `apex/env/NAME/<server-id>`
//! that takes one client, and two events beside it that wake whoever waits for the other
//! (`…/to-server`, `…/to-actor`), so neither side spins while a robot takes its time. An
//! actor claims a server by being its client: a second actor is refused that server and
//! takes the next one, so several servers of one name get an actor each. The limits here
//! must match `python/apexrl/transport.py`'s: an opener asks at most what the creator set.

use crate::{TransportError, ipc_err};
use iceoryx2::pending_response::PendingResponse;
use iceoryx2::port::client::Client;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use iceoryx2::service::builder::event::EventOpenError;
use iceoryx2::service::builder::request_response::RequestResponseOpenError;
use iceoryx2::service::port_factory::client::ClientCreateError;
use iceoryx2::service::static_config::messaging_pattern::MessagingPattern as Pattern;
use std::time::{Duration, Instant};

type Ipc = ipc::Service;

const PREFIX: &str = "apex/env";
const MAX_ACTIVE_REQUESTS: usize = 2;
const MAX_RESPONSE_BUFFER: usize = 2;

/// The ids of the servers of env `name` on this host, sorted (a dead server's stay listed
/// until iceoryx2 cleans up after it; claiming one fails).
pub fn env_servers(name: &str) -> Result<Vec<String>, TransportError> {
    quiet();
    let prefix = format!("{PREFIX}/{name}/");
    let mut ids = Vec::new();
    ipc::Service::list(Config::global_config(), |s| {
        let service = s.static_details.name().as_str();
        if matches!(
            s.static_details.messaging_pattern(),
            Pattern::RequestResponse(_)
        ) && let Some(id) = service.strip_prefix(&prefix)
            && !id.contains('/')
        {
            ids.push(id.to_string());
        }
        CallbackProgression::Continue
    })
    .map_err(|e| ipc_err("list the env servers")(&e))?;
    ids.sort();
    Ok(ids)
}

/// iceoryx2 logs to the console on its own: only its errors, unless IOX2_LOG_LEVEL says
/// otherwise (that no config file exists is expected: the limits are set here).
fn quiet() {
    set_log_level_from_env_or(LogLevel::Error);
}

/// Why a server could not be claimed.
#[derive(Debug)]
pub enum Claim {
    /// Another actor is its client.
    Taken,
    /// It went away (or is going).
    Gone,
    Failed(TransportError),
}

/// A claimed env server: a question's answer awaited on an event; two may be under way.
pub struct EnvPort {
    client: Client<Ipc, [u8], (), [u8], ()>,
    to_server: Notifier<Ipc>,
    to_actor: Listener<Ipc>,
    id: String,
    _node: Node<Ipc>,
}

impl EnvPort {
    /// Becomes the client of server `id` of env `name`.
    pub fn claim(name: &str, id: &str) -> Result<Self, Claim> {
        let fail = |what: &str| {
            let what = format!("env server {name}/{id}: {what}");
            move |e: &dyn std::fmt::Debug| Claim::Failed(ipc_err(what)(e))
        };
        quiet();
        let node = NodeBuilder::new()
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Ipc>()
            .map_err(|e| fail("create node")(&e))?;
        let base = format!("{PREFIX}/{name}/{id}");
        let service_name = |n: &str| ServiceName::new(n).map_err(|e| fail("service name")(&e));
        let service = node
            .service_builder(&service_name(&base)?)
            .request_response::<[u8], [u8]>()
            .max_clients(1)
            .max_servers(1)
            .max_active_requests_per_client(MAX_ACTIVE_REQUESTS)
            .max_response_buffer_size(MAX_RESPONSE_BUFFER)
            .open()
            .map_err(|e| match e {
                RequestResponseOpenError::DoesNotExist
                | RequestResponseOpenError::IsMarkedForDestruction => Claim::Gone,
                e => fail("open")(&e),
            })?;
        let client = service
            .client_builder()
            .initial_max_slice_len(4096)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(|e| match e {
                ClientCreateError::ExceedsMaxSupportedClients => Claim::Taken,
                e => fail("client")(&e),
            })?;
        let event = |suffix: &str| -> Result<_, Claim> {
            node.service_builder(&service_name(&format!("{base}{suffix}"))?)
                .event()
                .open()
                .map_err(|e| match e {
                    EventOpenError::DoesNotExist => Claim::Gone,
                    e => fail("event")(&e),
                })
        };
        let to_server = event("/to-server")?
            .notifier_builder()
            .create()
            .map_err(|e| fail("notifier")(&e))?;
        let to_actor = event("/to-actor")?
            .listener_builder()
            .create()
            .map_err(|e| fail("listener")(&e))?;
        Ok(Self {
            client,
            to_server,
            to_actor,
            id: id.to_string(),
            _node: node,
        })
    }

    /// The server's id.
    pub fn id(&self) -> &str {
        &self.id
    }

    /// Sends `question` and waits for its answer ([`EnvPort::send`], [`EnvPort::wait`]).
    pub fn ask(
        &self,
        question: &[u8],
        tick: Duration,
        waiting: impl FnMut(Duration) -> bool,
    ) -> Result<Option<Vec<u8>>, TransportError> {
        let pending = self.send(question)?;
        self.wait(&pending, tick, waiting)
    }

    /// Sends `question`, and wakes the server; at most two may be under way at once.
    pub fn send(&self, question: &[u8]) -> Result<Pending, TransportError> {
        let pending = self
            .client
            .loan_slice_uninit(question.len())
            .map_err(|e| ipc_err("loan a question")(&e))?
            .write_from_slice(question)
            .send()
            .map_err(|e| ipc_err("send a question")(&e))?;
        self.to_server
            .notify()
            .map_err(|e| ipc_err("wake the env server")(&e))?;
        Ok(Pending(pending))
    }

    /// Waits for the answer to `pending` without spinning: `waiting(elapsed)` is called every
    /// `tick` while none has come, and gives up by returning `false` (the server died, or a
    /// stop). `Ok(None)`: given up.
    pub fn wait(
        &self,
        pending: &Pending,
        tick: Duration,
        mut waiting: impl FnMut(Duration) -> bool,
    ) -> Result<Option<Vec<u8>>, TransportError> {
        let start = Instant::now();
        loop {
            if let Some(answer) = pending
                .0
                .receive()
                .map_err(|e| ipc_err("receive an answer")(&e))?
            {
                return Ok(Some(answer.payload().to_vec()));
            }
            if !waiting(start.elapsed()) {
                return Ok(None);
            }
            // The wake-up of another question's answer, too: then this one is looked at again.
            self.to_actor
                .timed_wait(|_| {}, tick)
                .map_err(|e| ipc_err("wait for the env server")(&e))?;
        }
    }
}

/// A question under way.
pub struct Pending(PendingResponse<Ipc, [u8], (), [u8], ()>);
