//! Carries the bytes of [`apex_proto::wire`] messages between the processes of a run. On one
//! host that is iceoryx2 shared memory: a publisher writes a message once into shared memory
//! and each subscriber reads it in place.
//!
//! Every receiving role has one *wake* event (`apex/<run>/wake-<role>`): a sender notifies it
//! after each message, and the receiver sleeps on it instead of polling, which matters when
//! actors oversubscribe the cores.
//!
//! Pitfalls this module exists to handle (see ARCHITECTURE.md, measured before this code):
//! iceoryx2 silently drops messages published before a subscriber connected, so senders
//! [`Sender::wait_for_receivers`] first; its default limits (2 publishers, buffer 2) do not
//! suit many actors, so every service's limits come from [`TransportConfig`]; killed
//! processes leave `/dev/shm/iox2_*` files, which [`Link::new`] cleans up.

mod config;
mod link;

pub use config::TransportConfig;
pub use link::{Link, Receiver, Sender, Wake};

#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    #[error("iceoryx2: {what}: {detail}")]
    Ipc { what: String, detail: String },
    #[error(
        "no receiver on {service} after {waited_ms} ms: is the run's apex-replay (or learner) up, with the same --run-id?"
    )]
    NoReceiver { service: String, waited_ms: u128 },
}

pub(crate) fn ipc(what: impl Into<String>) -> impl FnOnce(&dyn std::fmt::Debug) -> TransportError {
    let what = what.into();
    move |e| TransportError::Ipc {
        what,
        detail: format!("{e:?}"),
    }
}
