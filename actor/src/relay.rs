//! A remote host's weights relay (`apex-actor --relay`): one download of each new policy for
//! all of the host's actors (those started with `--via-relay`), instead of one per actor.
//!
//! Each remote actor otherwise asks the run for the newest weights over its own zenoh
//! session, so a host of N actors downloads every policy N times. Behind a 50 Mbit/s link,
//! 20 MB reached 4 actor processes in 4.26× the time it took to reach one, and 1.02× behind
//! a relay; behind 50 ms and 1 % loss, where the loss and not the bandwidth holds a download
//! back, in 1.09× and 0.99× (`scripts/bench-remote-weights`).
//!
//! The relay joins the run as an actor does, with an actor's certificate and rights (it asks
//! for weights and hears the run's stop; it sends nothing), asks for each newer snapshot, and
//! publishes it on the host's shared memory, where an actor that starts (or restarts) late
//! gets the newest at once. The actors keep their own links for everything else, so a relay
//! that dies costs them new weights until it is back, nothing more. It exits 0 when the run
//! ends.

use crate::ActorError;
use crate::process::join_run;
use apex_proto::wire::{Stop, WeightSnapshot};
use apex_proto::{RunId, Service};
use apex_telemetry::Metrics;
use apex_transport::{TransportConfig, TransportError};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// How often the relay looks for a newer snapshot (it arrives in the background) and for the
/// run's stop: a few ms next to the download of a policy.
const POLL: Duration = Duration::from_millis(20);

/// The id a relay joins with: apart from the run's own actors (0, 1, …) and the default ids
/// of remote ones (high bit set, from host and pid), though it never sends transitions.
const RELAY_ID: u32 = u32::MAX;

/// Relays run `run`'s weights from `connect` to this host's actors until `stop` is raised or
/// the run ends; waits, with backoff, for a run that is not up yet.
pub fn relay_weights(
    connect: &[String],
    transport: &TransportConfig,
    run: &RunId,
    metrics: &Metrics,
    stop: &AtomicBool,
) -> Result<(), ActorError> {
    let relayed = metrics.counter(
        "apex_relay_weights_total",
        "Weight snapshots downloaded once and published to this host's actors.",
        &[],
    );
    let bytes = metrics.counter(
        "apex_relay_weights_bytes_total",
        "Bytes of those snapshots.",
        &[],
    );
    let refused = metrics.counter(
        "apex_relay_weights_rejected_total",
        "Snapshots not relayed: not a weights message of this run.",
        &[],
    );
    let actors = metrics.gauge(
        "apex_relay_actors",
        "This host's actors connected to the relay.",
        &[],
    );
    let Some((link, run_dir)) = join_run(connect, transport, run, (RELAY_ID, None), stop)? else {
        return Ok(());
    };
    let limits = run_dir.section("transport")?;
    let link = link.with_host_relay(run, &limits, "apex-weights-relay")?;
    let relay = link
        .relay(Service::Weights)?
        .ok_or(TransportError::NotCarried {
            service: "weights",
            carrier: "a link without a host relay",
        })?;
    let over = link.receiver(Service::Stop)?;
    tracing::info!(
        run = run.as_str(),
        "relaying the run's weights to this host's actors"
    );
    let hash = run.hash();
    while !stop.load(Ordering::Relaxed) {
        let n = relay.pump(|b| {
            let ok = WeightSnapshot::view(b, hash, None).is_ok();
            if !ok {
                refused.inc(1);
            }
            ok
        })?;
        if n > 0 {
            if relayed.get() == 0 {
                tracing::info!(
                    bytes = n,
                    "first weights: this host's actors can act with them"
                );
            }
            tracing::debug!(bytes = n, "weights relayed");
            relayed.inc(1);
            bytes.inc(n as u64);
        }
        actors.set(relay.receivers() as f64);
        let mut ended = false;
        over.drain(|b| ended |= Stop::decode(b, hash).is_ok())?;
        if ended {
            tracing::info!("the run is over: stopping");
            break;
        }
        std::thread::sleep(POLL);
    }
    Ok(())
}
