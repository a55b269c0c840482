//! What a process on another host may do on the run's zenoh router, and counting what it was
//! refused.
//!
//! Every client of the router (the replay's process) is on another host — the processes of
//! the run's own host use shared memory, and the replay itself is the router's own session,
//! which access control does not judge. A client is authenticated by its certificate when the
//! run uses TLS, and its certificate's common name is its identity: each name of the run's
//! fleet is a subject of its own that may put transitions and control and ask to join only
//! under key expressions of its name ([`named`]), so zenoh itself refuses a put under
//! another's. Every name may also subscribe to stop and acknowledgements, ask for newer weights
//! (the replay answers; see [`crate::net`]), and see which of those have a receiver. Anything
//! else is denied: it cannot publish or serve weights, read transitions, or reach sampling
//! (which never leaves the host anyway). Wildcard subscriptions (`apex/**`) are denied too,
//! since a rule must cover the whole key expression. Without TLS there is no identity: one
//! subject for anyone, under any name.
//!
//! zenoh 1.10 reports its decisions only as `trace` events of its access-control module (its
//! drop statistics need its `stats` feature and its admin space, both off here); [`layer`] is
//! that module's one trace subscriber. It counts the refusals of real messages ([`denied`], the
//! replay's `apex_replay_acl_denied_total`) and keeps the first of each kind with the peer's
//! identity (interface, certificate name, link, zenoh id) for the replay to log
//! ([`take_refusals`]). This reads zenoh's words, so it is pinned twice: zenoh's version is
//! exact (`=1.10.2`), and `remote_actors::an_actor_with_a_valid_certificate_may_not_publish_…`
//! fails when a refusal is no longer counted. zenoh also decides every kind of message for a
//! key expression ahead, when a peer declares it (its cache): those nine decisions follow a
//! "caching permissions" event on the same thread, and are not counted — which needs each peer
//! to match one subject (one decision per kind): one name, one subject.

use apex_proto::{RunId, Service};
use serde_json::{Value, json};
use std::cell::Cell;
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};
use tracing::field::{Field, Visit};
use tracing::{Event, Subscriber};
use tracing_subscriber::Layer;
use tracing_subscriber::filter::Targets;
use tracing_subscriber::layer::Context;

/// Who may act on the router: the names of a run's certificates, one subject each, or (no
/// TLS) anyone, under any name.
pub(crate) enum Fleet<'a> {
    Names(&'a [String]),
    Anyone,
}

/// The router's `access_control` section for `run`. An actor's transitions, control and join
/// question go to key expressions of its name (`apex/<run>/transitions/<name>`, [`named`]):
/// each name is a subject of its own, matched by its certificate's common name, that may put
/// and ask only under its name. What every actor shares (weights, stop, acks) is one set of
/// rules for all.
pub(crate) fn config(run: &RunId, fleet: &Fleet) -> Value {
    use Service::*;
    let rule = |id: &str, flow: &str, messages: &[&str], keys: Vec<String>| json!({ "id": id, "flows": [flow], "messages": messages, "permission": "allow", "key_exprs": keys });
    let keys = |services: &[Service]| services.iter().map(|&s| run.service(s)).collect();
    let any_name = |services: &[Service]| services.iter().map(|&s| named(run, s, "*")).collect();
    let mut rules = vec![
        rule(
            "subscribe",
            "ingress",
            &["declare_subscriber"],
            keys(&[Stop, Acks]),
        ),
        rule("ask-weights", "ingress", &["query"], keys(&[Weights])),
        rule("receive", "egress", &["put"], keys(&[Stop, Acks])),
        rule(
            "is-answered",
            "egress",
            &["reply"],
            [keys(&[Weights]), any_name(&[Join])].concat(),
        ),
        rule(
            "sees-receivers",
            "egress",
            &["declare_subscriber", "declare_queryable"],
            [keys(&[Weights]), any_name(&[Transitions, Control, Join])].concat(),
        ),
    ];
    let shared: Vec<Value> = rules.iter().map(|r| r["id"].clone()).collect();
    let names: Vec<&str> = match fleet {
        Fleet::Names(names) => names.iter().map(String::as_str).collect(),
        Fleet::Anyone => vec!["*"],
    };
    let (mut subjects, mut policies) = (Vec::new(), Vec::new());
    for (i, name) in names.iter().enumerate() {
        let (sends, asks) = (format!("sends-{i}"), format!("asks-{i}"));
        let own = |services: &[Service]| services.iter().map(|&s| named(run, s, name)).collect();
        rules.push(rule(
            &sends,
            "ingress",
            &["put"],
            own(&[Transitions, Control]),
        ));
        rules.push(rule(&asks, "ingress", &["query"], own(&[Join])));
        let subject = format!("actor-{i}");
        subjects.push(match fleet {
            Fleet::Names(_) => json!({ "id": subject, "cert_common_names": [name] }),
            Fleet::Anyone => json!({ "id": subject }),
        });
        let mut ids = shared.clone();
        ids.extend([json!(sends), json!(asks)]);
        policies.push(json!({ "rules": ids, "subjects": [subject] }));
    }
    json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    })
}

/// The key expression of `service` for the actor named `name` (its certificate's common name),
/// or for all of them (`*`).
pub(crate) fn named(run: &RunId, service: Service, name: &str) -> String {
    format!("{}/{name}", run.service(service))
}

/// zenoh's access-control module, whose `trace` events carry its decisions.
const ACL_TARGET: &str = "zenoh::net::routing::interceptor::access_control";
/// Decisions zenoh makes ahead when it caches a key expression: one per kind of message.
const CACHED_KINDS: u32 = 9;
/// Distinct refusals kept for the log at most; later ones are only counted.
const KEPT_AT_MOST: usize = 256;

static DENIED: AtomicU64 = AtomicU64::new(0);
static REFUSALS: Mutex<Refusals> = Mutex::new(Refusals {
    seen: Vec::new(),
    names: Vec::new(),
    fresh: Vec::new(),
});

thread_local! {
    /// Decisions still to come of a cache computation on this thread.
    static CACHING: Cell<u32> = const { Cell::new(0) };
}

/// Messages and declarations the router refused in this process so far.
pub fn denied() -> u64 {
    DENIED.load(Ordering::Relaxed)
}

/// The refusals of a new kind (peer, message, key) since the last call, each as one line
/// that names the peer.
pub fn take_refusals() -> Vec<String> {
    REFUSALS
        .lock()
        .map(|mut r| std::mem::take(&mut r.fresh))
        .unwrap_or_default()
}

/// The tracing layer that counts refusals; the process's logging installs it.
pub fn layer<S>() -> impl Layer<S>
where
    S: Subscriber + for<'a> tracing_subscriber::registry::LookupSpan<'a>,
{
    Decisions.with_filter(Targets::new().with_target(ACL_TARGET, tracing::Level::TRACE))
}

struct Refusals {
    /// (zid, what) of the refusals kept.
    seen: Vec<(String, String)>,
    /// zid → the identity zenoh named it with.
    names: Vec<(String, String)>,
    fresh: Vec<String>,
}

impl Refusals {
    fn name(&mut self, zid: &str, subject: &str) {
        if self.names.len() < KEPT_AT_MOST && !self.names.iter().any(|(z, _)| z == zid) {
            self.names.push((zid.to_string(), subject.to_string()));
        }
    }

    fn refused(&mut self, zid: &str, what: &str) {
        if self.seen.len() >= KEPT_AT_MOST || self.seen.iter().any(|(z, w)| z == zid && w == what) {
            return;
        }
        self.seen.push((zid.to_string(), what.to_string()));
        let who = self
            .names
            .iter()
            .find(|(z, _)| z == zid)
            .map_or(zid, |(_, n)| n.as_str());
        self.fresh.push(format!("{who}: {what}"));
    }
}

struct Decisions;

impl<S: Subscriber> Layer<S> for Decisions {
    fn on_event(&self, event: &Event<'_>, _: Context<'_, S>) {
        let mut text = Message(String::new());
        event.record(&mut text);
        let text = text.0;
        if text.starts_with("ACL (") && text.contains("caching permissions") {
            CACHING.set(CACHED_KINDS);
            return;
        }
        let cached = text.strip_prefix("Using cached result: ");
        let decision = cached.unwrap_or(&text);
        let (who, what, refused) = match decision.split_once(" is unauthorized to ") {
            Some((who, what)) => (who, what, true),
            None => match decision.split_once(" is authorized to ") {
                Some((who, what)) => (who, what, false),
                None => return,
            },
        };
        let Ok(mut r) = REFUSALS.lock() else { return };
        let zid = match who.split_once(" on ") {
            Some((zid, subject)) => {
                r.name(zid, subject);
                zid
            }
            None => who,
        };
        if cached.is_none() && CACHING.get() > 0 {
            CACHING.set(CACHING.get() - 1);
            return;
        }
        if refused {
            DENIED.fetch_add(1, Ordering::Relaxed);
            r.refused(zid, what);
        }
    }
}

struct Message(String);

impl Visit for Message {
    fn record_debug(&mut self, field: &Field, value: &dyn std::fmt::Debug) {
        if field.name() == "message" {
            self.0 = format!("{value:?}");
        }
    }
}
