//! Which process may act as which actor id. An actor id (its stream, its metrics, the
//! evaluations it runs) belongs to the first process that joins as it, from where that process
//! is: this host, or the name another host's link authenticated ([`Origin::Peer`]: its
//! certificate's common name, which zenoh's access control ties to the key a message comes on).
//! A message for an id another origin holds is refused before it touches anything of that
//! actor, so no certificate can pose as another's actor, and a peer's made-up ids create no
//! state.
//!
//! A second process asking for an id whose holder is still alive (a message within
//! [`LEASE`]) is refused as [`IN_USE`], naming both; it passes once the holder has been silent
//! for the lease: a restarted or moved actor gets its id back, a duplicate never does. The run's
//! own actors (this host) always get theirs.

use crate::links::LEASE;
use apex_proto::wire::{Hello, IN_USE};
use apex_transport::Origin;
use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Instant;

/// The table, shared by the join question's answers (zenoh's threads) and the server's loop.
pub(crate) type Shared = Arc<Mutex<Identities>>;

/// What [`Identities::speaks_for`] found.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Speaks {
    Yes,
    /// Another process holds the id.
    NotItsActor,
    /// Nobody holds it yet: no hello was taken for it (since a restart, or ever).
    Unclaimed,
}

#[derive(Default)]
pub(crate) struct Identities {
    held: HashMap<u32, Holder>,
}

struct Holder {
    /// `None`: a process of this host.
    peer: Option<String>,
    host: String,
    pid: u32,
    seen: Instant,
}

impl Holder {
    fn is(&self, origin: Origin) -> bool {
        match origin {
            Origin::Host => self.peer.is_none(),
            Origin::Peer(name) => self.peer.as_deref() == Some(name),
            Origin::Router => false,
        }
    }

    fn who(&self) -> String {
        let origin = self.peer.as_deref().map_or("this host's", |n| n);
        format!("{origin} on host {:?} (pid {})", self.host, self.pid)
    }
}

impl Identities {
    /// `origin` asks to act as `hello.id` (a join question, or a hello): the id is its now,
    /// or the refusal says who holds it.
    pub(crate) fn claim(&mut self, origin: Origin, hello: &Hello) -> Result<(), String> {
        let peer = match origin {
            Origin::Host => None,
            Origin::Peer(name) => Some(name.to_string()),
            Origin::Router => return Err("the router does not act".into()),
        };
        let asker = Holder {
            peer,
            host: hello.host.clone(),
            pid: hello.pid,
            seen: Instant::now(),
        };
        if let Some(h) = self.held.get(&hello.id) {
            let same = h.is(origin) && h.host == hello.host && h.pid == hello.pid;
            let alive = h.seen.elapsed() < LEASE;
            if !same && alive && origin != Origin::Host {
                return Err(format!(
                    "{IN_USE}actor {} is {}; {} may not act as it too: give it another --actor-id (it passes once the holder is silent for {} s)",
                    hello.id,
                    h.who(),
                    asker.who(),
                    LEASE.as_secs()
                ));
            }
            if !same {
                tracing::info!(actor = hello.id, from = %h.who(), to = %asker.who(), "actor id taken over");
            }
        }
        self.held.insert(hello.id, asker);
        Ok(())
    }

    /// Whether a message of `origin` may speak for `actor`: this host's always (an id nobody
    /// holds becomes its), another host's only under the name that holds it. Marks the holder
    /// alive.
    pub(crate) fn speaks_for(&mut self, origin: Origin, actor: u32) -> Speaks {
        match self.held.get_mut(&actor) {
            Some(h) if h.is(origin) => {
                h.seen = Instant::now();
                Speaks::Yes
            }
            _ if origin == Origin::Host => {
                let holder = Holder {
                    peer: None,
                    host: apex_proto::wire::hostname(),
                    pid: 0,
                    seen: Instant::now(),
                };
                self.held.entry(actor).or_insert(holder);
                Speaks::Yes
            }
            Some(_) => Speaks::NotItsActor,
            None => Speaks::Unclaimed,
        }
    }

    /// Whether some process holds `actor` (else nothing is sent to it).
    pub(crate) fn held(&self, actor: u32) -> bool {
        self.held.contains_key(&actor)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    fn hello(id: u32, host: &str, pid: u32) -> Hello {
        Hello {
            role: apex_proto::wire::Role::Actor,
            id,
            pid,
            spec_hash: 0,
            net_hash: 0,
            stream: 0,
            spec_json: String::new(),
            host: host.into(),
        }
    }

    #[test]
    fn an_id_is_its_holders_until_it_falls_silent_and_this_host_always_wins() {
        let mut ids = Identities::default();
        let (r1, r2) = (Origin::Peer("robot-1"), Origin::Peer("robot-2"));
        // Nobody holds 100: no peer speaks for it, and nothing of it is kept.
        assert_eq!(ids.speaks_for(r2, 100), Speaks::Unclaimed);
        assert!(!ids.held(100));
        ids.claim(r1, &hello(100, "a", 1)).unwrap();
        assert_eq!(ids.speaks_for(r1, 100), Speaks::Yes);
        assert_eq!(ids.speaks_for(r2, 100), Speaks::NotItsActor);
        // Another certificate, or the same one from another host or process: refused, both named.
        for (origin, host, pid) in [(r2, "b", 2), (r1, "b", 3), (r1, "a", 4)] {
            let why = ids.claim(origin, &hello(100, host, pid)).unwrap_err();
            assert!(why.starts_with(IN_USE), "{why}");
            assert!(why.contains("robot-1 on host \"a\" (pid 1)"), "{why}");
            assert!(
                why.contains(&format!("host \"{host}\" (pid {pid})")),
                "{why}"
            );
        }
        // The same process asking again (its join, then its hello) keeps it.
        ids.claim(r1, &hello(100, "a", 1)).unwrap();
        // Silent for the lease (it died): the next asker gets it.
        ids.held.get_mut(&100).unwrap().seen -= LEASE + Duration::from_millis(1);
        ids.claim(r2, &hello(100, "b", 2)).unwrap();
        assert_eq!(ids.speaks_for(r2, 100), Speaks::Yes);
        assert_eq!(ids.speaks_for(r1, 100), Speaks::NotItsActor);
        // This host's actors are the run's own: theirs whoever held it, and no peer's after.
        ids.claim(Origin::Host, &hello(100, "learner", 9)).unwrap();
        assert_eq!(ids.speaks_for(Origin::Host, 100), Speaks::Yes);
        assert_eq!(ids.speaks_for(r2, 100), Speaks::NotItsActor);
        assert!(ids.claim(r2, &hello(100, "b", 2)).is_err());
        assert_eq!(
            ids.speaks_for(Origin::Host, 7),
            Speaks::Yes,
            "this host's pass unclaimed"
        );
        assert!(ids.held(7) && ids.claim(r1, &hello(7, "a", 1)).is_err());
    }
}
