//! The join question of actors on other hosts (a [`Hello`] asked over zenoh): the replay
//! answers with the run's spec and config ([`RunInfo`]), or refuses naming what differs.
//!
//! A run whose env is served where its actors are (`ext:NAME`, every actor remote) has no
//! env on the learner's host to take the spec from: its first actor brings it. Until one
//! does, the replay does nothing else ([`await_spec`]): it adopts the first valid spec of the
//! run's env that a join question carries, writes it as the run's `spec.json` (which the
//! learner waits for) and answers; every later actor is held to it.

use crate::identity::Shared;
use apex_proto::wire::{Hello, IN_USE, Role, RunInfo};
use apex_proto::{RunId, RunSpec, Service};
use apex_telemetry::Counter;
use apex_transport::{Link, Origin, TransportConfig, TransportError};
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// The answer to a remote actor's join question: the run's spec and config while it says
/// nothing of its env (spec hash 0: it asks what the run is), the same once its env matches
/// the run's, and a refusal naming what differs otherwise (both specs, when the actor brought
/// its own), or who holds the actor id it asks for ([`crate::identity`]). Runs on zenoh's
/// threads.
pub(crate) fn join_answer(
    run: u64,
    spec: &RunSpec,
    info: RunInfo,
    refusals: Counter,
    identities: Shared,
) -> impl Fn(Origin, &[u8]) -> Result<Vec<u8>, String> + Send + Sync + 'static {
    let (spec_hash, spec_json) = (spec.hash(), info.spec_json.clone());
    let mut answer = Vec::new();
    info.encode(run, &mut answer);
    move |origin, asked| {
        let hello = Hello::decode(asked, run);
        let checked = match &hello {
            Ok(h) if h.spec_hash != 0 => h.check(spec_hash, None).map_err(|e| e.to_string()),
            Ok(_) => Ok(()),
            Err(e) => Err(e.to_string()),
        };
        let checked = match (checked, &hello) {
            (Ok(()), Ok(h)) => match identities.lock() {
                Ok(mut ids) => ids.claim(origin, h),
                Err(_) => Err("the replay is stopping".into()),
            },
            (c, _) => c,
        };
        match checked {
            Ok(()) => Ok(answer.clone()),
            Err(e) => {
                refusals.inc(1);
                let why = match hello {
                    Ok(_) if e.starts_with(IN_USE) => e,
                    Ok(h) if !h.spec_json.is_empty() => {
                        format!(
                            "this actor's env is {}; the run's is {spec_json}",
                            h.spec_json
                        )
                    }
                    _ => e,
                };
                tracing::warn!(error = %why, "an actor of another host was refused");
                Err(why)
            }
        }
    }
}

/// The largest join question or control message: a hello with the most env spec it may bring.
pub(crate) const LARGEST_QUESTION: usize = 2 << 20;

/// How long the first actor's answer is given to leave before the link it went out on closes.
const ANSWER_LEAVES: Duration = Duration::from_secs(1);

/// Waits, serving join questions on the run's zenoh endpoints, until an actor brings the spec
/// of `env_id`; writes it to `<run_dir>/spec.json` and returns it. `Ok(None)`: `stop` came
/// first.
pub fn await_spec(
    run: &RunId,
    transport: &TransportConfig,
    run_dir: &Path,
    env_id: &str,
    stop: &AtomicBool,
) -> Result<Option<RunSpec>, TransportError> {
    let config_path = run_dir.join("config.toml");
    let config_toml = std::fs::read_to_string(&config_path).map_err(|e| TransportError::Net {
        what: format!("read {}", config_path.display()),
        detail: e.to_string(),
    })?;
    let adopted: Arc<Mutex<Option<RunSpec>>> = Arc::default();
    let (hash, env, dir, found) = (
        run.hash(),
        env_id.to_string(),
        run_dir.to_path_buf(),
        adopted.clone(),
    );
    let mut transport = transport.clone();
    transport.largest_message = Some(LARGEST_QUESTION);
    let link = Link::for_role(run, &transport, Role::Replay, "apex-replay")?;
    let _served = link.serve(Service::Join, move |_, asked| {
        let hello = Hello::decode(asked, hash).map_err(|e| e.to_string())?;
        let mut held = found.lock().map_err(|_| "the replay is stopping".to_string())?;
        let spec = match held.as_ref() {
            Some(spec) => spec.clone(),
            None => {
                let spec = brought(&hello, &env)?;
                let json = serde_json::to_string_pretty(&spec).unwrap_or_default();
                apex_proto::write_atomic(&dir.join("spec.json"), json)
                    .map_err(|e| format!("the run could not keep the env's spec: {e}"))?;
                tracing::info!(actor = hello.id, host = hello.host, env = %env, "the run's env spec, from its first actor");
                held.insert(spec).clone()
            }
        };
        let run_json = serde_json::to_string(&spec).unwrap_or_default();
        if hello.spec_hash != 0 && hello.spec_hash != spec.hash() {
            return Err(format!("this actor's env is {}; the run's is {run_json}", hello.spec_json));
        }
        let mut answer = Vec::new();
        RunInfo {
            spec_json: run_json,
            config_toml: config_toml.clone(),
        }
        .encode(hash, &mut answer);
        Ok(answer)
    })?;
    let (start, mut said) = (Instant::now(), None::<Instant>);
    loop {
        if let Some(spec) = adopted.lock().ok().and_then(|s| s.clone()) {
            std::thread::sleep(ANSWER_LEAVES);
            return Ok(Some(spec));
        }
        if stop.load(Ordering::Relaxed) {
            return Ok(None);
        }
        if said.is_none_or(|t| t.elapsed() >= Duration::from_secs(10)) {
            said = Some(Instant::now());
            tracing::info!(env = %env_id, waited_s = start.elapsed().as_secs(), "waiting for the first actor to bring the env's spec (apex-actor --connect … --env {env_id})");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The spec `hello` brings for the run's env `env_id`, checked.
fn brought(hello: &Hello, env_id: &str) -> Result<RunSpec, String> {
    if hello.spec_json.is_empty() {
        return Err(format!(
            "the run waits for its env's spec: join with an env of {env_id} (apex-actor --env {env_id})"
        ));
    }
    let spec: RunSpec =
        serde_json::from_str(&hello.spec_json).map_err(|e| format!("the env spec brought: {e}"))?;
    spec.validate()
        .map_err(|e| format!("the env spec brought: {e}"))?;
    if spec.env_id != env_id {
        return Err(format!(
            "this actor brings {}; the run's env is {env_id}",
            spec.env_id
        ));
    }
    if spec.hash() != hello.spec_hash {
        return Err("the env spec brought does not match its hash".into());
    }
    Ok(spec)
}
