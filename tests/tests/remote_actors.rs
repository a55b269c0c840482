//! Actors on another host, over zenoh, as a user runs them: `apex train --actors 0 --listen …`
//! on the learner's side and `apex-actor --connect … --run-id …` with no copy of the run. Here
//! over loopback; `multi_host.rs` runs the same across network namespaces.

use apex_proto::wire::{Header, RunInfo, VERSION};
use apex_proto::{RunId, Service};
use apex_telemetry::{fetch, scrape_value};
use apex_tests::{
    Child, actor_hello, apex, apex_bin, bin, certs, check_accounts, free_port, kill_test_config,
    pid_of, read_json, run_bin, signal, spawn_replay, start_replay, test_run_id, text,
    tls_files as tls, wait_for,
};
use apex_transport::{Link, TransportConfig, TransportError};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const TARGET: f64 = -250.0;

/// `apex-actor --connect ENDPOINT --run-id ID` with its log in `dir/actor-ID.log`.
fn remote_actor(dir: &Path, endpoint: &str, run_id: &str, id: u32) -> Child {
    let log = std::fs::File::create(dir.join(format!("actor-{id}.log"))).unwrap();
    Child::spawn(
        Command::new(bin("apex-actor"))
            .args(["--connect", endpoint, "--run-id", run_id])
            .args(["--actor-id", &id.to_string()])
            .arg("--run-dir")
            .arg(dir.join(format!("actor-{id}")))
            .env("RUST_LOG", "info")
            .stdout(Stdio::null())
            .stderr(log),
    )
}

/// `apex train --actors 0 --listen ENDPOINT --run-id ID --run-dir RUN`: a run whose actors
/// are all remote, its launcher's own lines at info.
fn train_listening(run: &Path, endpoint: &str, id: &str) -> Command {
    let mut c = Command::new(apex_bin());
    c.args(["train", "--actors", "0", "--quiet", "--listen", endpoint])
        .args(["--run-id", id, "--run-dir"])
        .arg(run)
        .env("RUST_LOG", "warn,apex_run=info");
    c
}

fn wait_exit(child: &mut Child, limit: Duration) -> std::process::ExitStatus {
    wait_for("the process to exit", limit, || {
        child.0.try_wait().ok().flatten()
    })
}

#[test]
fn actors_on_another_host_only_learn_pendulum_and_stop_with_the_run() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let id = test_run_id("remote");
    // One actor is up long before the run: it waits, saying what for every 10 s (three
    // times, its backoff at its longest by then), and joins when the run comes.
    let mut early = remote_actor(dir.path(), &endpoint, &id, 100);
    let early_log =
        || std::fs::read_to_string(dir.path().join("actor-100.log")).unwrap_or_default();
    wait_for(
        "the early actor to say three times what it waits for",
        Duration::from_secs(60),
        || (early_log().matches("waiting for the replay of run").count() >= 3).then_some(()),
    );
    let start = Instant::now();
    let launcher = Child::spawn(
        train_listening(&run, &endpoint, &id)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped()),
    );
    let mut late = remote_actor(dir.path(), &endpoint, &id, 101);
    let out = {
        let mut l = launcher;
        let status = wait_exit(&mut l, Duration::from_secs(600));
        let stderr = std::io::read_to_string(l.0.stderr.take().unwrap()).unwrap_or_default();
        assert!(status.success(), "apex train: {stderr}");
        stderr
    };
    let wall = start.elapsed();
    // The launcher's output names each actor that joined, and where from.
    for id in [100, 101] {
        let joined = format!("actor={id}");
        assert!(
            out.lines()
                .any(|l| l.contains("actor joined from") && l.contains(&joined)),
            "{out}"
        );
    }
    for (actor, id) in [(&mut early, 100), (&mut late, 101)] {
        let status = wait_exit(actor, Duration::from_secs(30));
        let log = std::fs::read_to_string(dir.path().join(format!("actor-{id}.log"))).unwrap();
        assert!(status.success(), "actor {id}: {log}");
        assert!(log.contains("the run is over"), "actor {id}: {log}");
        assert!(log.contains("joined the run"), "actor {id}: {log}");
    }
    assert_eq!(
        std::fs::read_to_string(run.join("run-id")).unwrap().trim(),
        id
    );

    let summary = read_json(&run, "summary.json");
    let best = summary["best_eval_return"]
        .as_f64()
        .expect("an evaluation ran");
    assert!(best >= TARGET, "best eval return {best} < {TARGET}: {out}");
    let stats = read_json(&run, "replay-stats.json");
    assert_eq!(stats["rejected"], 0, "{stats}");
    // Access control let everything of an actor's part through.
    assert_eq!(stats["acl_denied"], 0, "{stats}");
    assert_eq!(stats["actor_hellos"], 2, "{stats}");
    assert!(
        stats["transitions_received"].as_u64().unwrap() >= summary["env_steps"].as_u64().unwrap(),
        "{stats}"
    );
    eprintln!(
        "all-remote Pendulum run: best {best:.1} in {:.1} s",
        wall.as_secs_f64()
    );
}

#[test]
fn a_replay_killed_under_remote_actors_comes_back_on_its_endpoint_and_they_go_on() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let run_s = run.to_str().unwrap().to_string();
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let id = test_run_id("remote-kill");
    let cfg = dir.path().join("run.toml");
    std::fs::write(
        &cfg,
        format!("checkpoint_every = 1000\n{}", kill_test_config()),
    )
    .unwrap();
    let log = std::fs::File::create(dir.path().join("launcher.log")).unwrap();
    let mut launcher = Child::spawn(
        train_listening(&run, &endpoint, &id)
            .arg("--config")
            .arg(&cfg)
            .stdout(Stdio::null())
            .stderr(log),
    );
    let mut actors = [100, 101].map(|n| (n, remote_actor(dir.path(), &endpoint, &id, n)));
    wait_for("a periodic checkpoint", Duration::from_secs(300), || {
        run.join("checkpoint/state.json").exists().then_some(())
    });
    let replay = pid_of(&run_s, "apex-replay").expect("the run's replay server");
    signal(replay, "-9");
    // The launcher starts the replay again on the same endpoint, from its segments; the remote
    // actors' links come back to it on their own and the run reaches its end and its target.
    let status = wait_exit(&mut launcher, Duration::from_secs(600));
    let out = std::fs::read_to_string(dir.path().join("launcher.log")).unwrap();
    assert!(status.success(), "apex train: {out}");
    let summary = read_json(&run, "summary.json");
    assert_eq!(summary["restarts"]["replay"], 1, "{summary}");
    let best = summary["best_eval_return"].as_f64().unwrap();
    assert!(best >= TARGET, "best eval return {best} < {TARGET}: {out}");
    let stats = read_json(&run, "replay-stats.json");
    // The new replay holds the old one's rows and went on taking the remote actors' batches.
    assert!(
        stats["recovery"]["rows_restored"].as_u64() > Some(0),
        "{stats}"
    );
    assert_eq!(stats["rejected"], 0, "{stats}");
    for (n, actor) in &mut actors {
        let status = wait_exit(actor, Duration::from_secs(30));
        let log = std::fs::read_to_string(dir.path().join(format!("actor-{n}.log"))).unwrap();
        assert!(status.success(), "actor {n}: {log}");
        assert!(log.contains("the run is over"), "actor {n}: {log}");
    }
    let files = [100, 101].map(|n| dir.path().join(format!("actor-{n}/actor-{n}.json")));
    check_accounts(&stats, &files);
    let learner = std::fs::read_to_string(run.join("logs/learner.log")).unwrap_or_default();
    assert!(learner.contains("the replay restarted"), "{learner}");
}

/// A replay alone, listening on `endpoint`, with `extra` in its config.
fn listening_replay(
    dir: &Path,
    id: &str,
    endpoints: &[&str],
    extra: &str,
) -> (Child, std::net::SocketAddr) {
    start_replay(
        dir,
        id,
        &format!("[transport]\nlisten = {endpoints:?}\n{extra}"),
    )
}

#[test]
fn the_run_refuses_an_actor_of_another_version_or_env_and_says_why() {
    let dir = tempfile::tempdir().unwrap();
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let id = test_run_id("refuse");
    let (mut server, addr) = listening_replay(dir.path(), &id, &[&endpoint], "");
    let run = RunId::new(&id).unwrap();
    let link = Link::remote(
        &run,
        &TransportConfig::default(),
        std::slice::from_ref(&endpoint),
    )
    .unwrap();
    let hello = |spec_hash: u64| actor_hello(run.hash(), 7, spec_hash);
    let ask = |bytes: &[u8]| {
        wait_for(
            "the replay to answer",
            Duration::from_secs(30),
            || match link.ask(Service::Join, bytes, Duration::from_secs(2)) {
                Ok(None) => None,
                other => Some(other),
            },
        )
    };
    // Asking what the run is: its spec and config, no files needed on this side.
    let info = RunInfo::decode(&ask(&hello(0)).unwrap().unwrap(), run.hash()).unwrap();
    assert!(info.spec_json.contains("Pendulum-v1"), "{}", info.spec_json);
    assert!(info.config_toml.contains(&endpoint), "{}", info.config_toml);
    // Started for another env: refused, naming it.
    match ask(&hello(12345)) {
        Err(TransportError::Refused(why)) => assert!(why.contains("env spec"), "{why}"),
        other => panic!("expected a refusal, got {other:?}"),
    }
    // Built from another protocol version: refused, naming both versions.
    let mut old = hello(0);
    old[4..6].copy_from_slice(&(VERSION - 1).to_le_bytes());
    assert!(Header::peek(&old).is_err());
    match ask(&old) {
        Err(TransportError::Refused(why)) => {
            assert!(why.contains(&format!("version {}", VERSION - 1)), "{why}");
            assert!(why.contains(&VERSION.to_string()), "{why}");
        }
        other => panic!("expected a refusal, got {other:?}"),
    }
    let page = fetch(addr, "/metrics").unwrap();
    assert_eq!(
        scrape_value(&page, "apex_replay_joins_refused_total"),
        Some(2.0),
        "{page}"
    );
    assert!(server.terminate(Duration::from_secs(10)).is_some());
}

#[test]
fn plaintext_beyond_loopback_needs_insecure() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let args = [
        "train",
        "--actors",
        "0",
        "--listen",
        "tcp/0.0.0.0:7447",
        "--steps",
        "1",
    ];
    let out = apex(
        &args
            .iter()
            .copied()
            .chain(["--run-dir", run.to_str().unwrap()])
            .collect::<Vec<_>>(),
        Duration::from_secs(60),
    );
    assert!(!out.status.success());
    let err = text(&out.stderr);
    assert!(
        err.contains("transport.listen") && err.contains("--insecure"),
        "{err}"
    );
    // The processes on their own refuse it too: a replay whose config listens in plaintext
    // beyond loopback, and an actor told to connect in plaintext beyond it.
    let replay = dir.path().join("replay");
    std::fs::create_dir_all(&replay).unwrap();
    let spec = apex_envs::make("Pendulum-v1").unwrap().spec().clone();
    std::fs::write(
        replay.join("spec.json"),
        serde_json::to_string(&spec).unwrap(),
    )
    .unwrap();
    let listen = format!("tcp/0.0.0.0:{}", free_port());
    let config = format!("seed = 1\n[transport]\nlisten = [\"{listen}\"]\n");
    std::fs::write(replay.join("config.toml"), config).unwrap();
    let dir_arg = replay.to_str().unwrap();
    let out = run_bin(
        "apex-replay",
        &["--run-dir", dir_arg, "--run-id", "plain"],
        Duration::from_secs(30),
    );
    let err = text(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(
        err.contains("transport.listen") && err.contains("--insecure"),
        "{err}"
    );
    for connect in ["tcp/192.0.2.1:7447", "tcp/0.0.0.0:7447"] {
        let args = [
            "--connect",
            connect,
            "--run-id",
            "plain",
            "--run-dir",
            dir_arg,
        ];
        let out = run_bin("apex-actor", &args, Duration::from_secs(30));
        let err = text(&out.stderr);
        assert!(!out.status.success(), "{err}");
        assert!(err.contains(connect) && err.contains("--insecure"), "{err}");
    }
}

#[test]
fn a_remote_actor_whose_build_steps_another_env_than_the_run_exits_78() {
    let dir = tempfile::tempdir().unwrap();
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let id = test_run_id("mismatch");
    // The run's Pendulum-v1 has episodes of 100 steps; this build's has 200.
    let mut spec = apex_envs::make("Pendulum-v1").unwrap().spec().clone();
    spec.max_episode_steps = 100;
    let json = serde_json::to_string(&spec).unwrap();
    std::fs::write(dir.path().join("spec.json"), &json).unwrap();
    let mut cfg = apex_run::TrainConfig::preset("Pendulum-v1").unwrap();
    cfg.transport.listen = vec![endpoint.clone()];
    std::fs::write(dir.path().join("config.toml"), cfg.to_toml()).unwrap();
    let (mut server, _) = spawn_replay(dir.path(), &id);
    let mut actor = remote_actor(dir.path(), &endpoint, &id, 7);
    let status = wait_exit(&mut actor, Duration::from_secs(60));
    let log = std::fs::read_to_string(dir.path().join("actor-7.log")).unwrap();
    // Started again unchanged it would be refused again: systemd must not restart it.
    assert_eq!(status.code(), Some(78), "{log}");
    assert!(
        log.contains("this build's Pendulum-v1") && log.contains("max_episode_steps: 100"),
        "{log}"
    );
    assert!(server.terminate(Duration::from_secs(10)).is_some());
}

/// A replay alone on a TLS `endpoint`, with the learner's certificate of `certs`.
fn tls_replay(
    dir: &Path,
    id: &str,
    endpoints: &[&str],
    certs: &Path,
) -> (Child, std::net::SocketAddr) {
    let t = tls(certs, "learner");
    let extra = format!(
        "[transport.tls]\nca = {:?}\ncert = {:?}\nkey = {:?}\n",
        t.ca, t.cert, t.key
    );
    listening_replay(dir, id, endpoints, &extra)
}

#[test]
fn over_tls_only_actors_with_a_certificate_of_the_run_get_in() {
    let dir = tempfile::tempdir().unwrap();
    let (ours, theirs) = (dir.path().join("certs"), dir.path().join("other-ca"));
    certs(&ours, &["learner", "robot-1"]);
    certs(&theirs, &["robot-2"]);
    // robot-3's key never leaves it: it asks, the CA's machine signs, the certificate goes back.
    let robot_3 = dir.path().join("robot-3");
    let d = |p: &Path| p.to_str().unwrap().to_string();
    for args in [
        vec![
            "certs".into(),
            "request".into(),
            "robot-3".into(),
            "--dir".into(),
            d(&robot_3),
        ],
        vec![
            "certs".into(),
            "sign".into(),
            d(&robot_3.join("robot-3.csr")),
            "--dir".into(),
            d(&ours),
        ],
    ] {
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let out = apex(&args, Duration::from_secs(30));
        assert!(out.status.success(), "{}", text(&out.stderr));
    }
    assert!(!ours.join("robot-3.key").exists());
    for f in ["ca.pem", "robot-3.pem"] {
        std::fs::copy(ours.join(f), robot_3.join(f)).unwrap();
    }
    let endpoint = format!("tls/127.0.0.1:{}", free_port());
    let quic = format!("quic/127.0.0.1:{}", free_port());
    let id = test_run_id("tls");
    let run = RunId::new(&id).unwrap();
    let (mut server, addr) = tls_replay(dir.path(), &id, &[&endpoint, &quic], &ours);
    let hello = actor_hello(run.hash(), 7, 0);
    // With a certificate of the run's CA: answered.
    let good = TransportConfig {
        tls: Some(tls(&ours, "robot-1")),
        ..Default::default()
    };
    let link = wait_for("a TLS session", Duration::from_secs(30), || {
        Link::remote(&run, &good, std::slice::from_ref(&endpoint)).ok()
    });
    let reply = wait_for("the join answer", Duration::from_secs(30), || {
        link.ask(Service::Join, &hello, Duration::from_secs(2))
            .ok()
            .flatten()
    });
    assert!(RunInfo::decode(&reply, run.hash()).is_ok());
    // So is the robot whose request the CA signed, with its own key.
    let signed = TransportConfig {
        tls: Some(tls(&robot_3, "robot-3")),
        ..Default::default()
    };
    let link_3 = Link::remote(&run, &signed, std::slice::from_ref(&endpoint)).unwrap();
    let reply = wait_for("robot-3's join answer", Duration::from_secs(30), || {
        let hello = actor_hello(run.hash(), 8, 0);
        link_3
            .ask(Service::Join, &hello, Duration::from_secs(2))
            .ok()
            .flatten()
    });
    assert!(RunInfo::decode(&reply, run.hash()).is_ok());
    // Plaintext to the TLS endpoint: no session, nothing asked.
    let plain = endpoint.replacen("tls/", "tcp/", 1);
    let refused = Link::remote(&run, &TransportConfig::default(), &[plain])
        .map(|l| l.ask(Service::Join, &hello, Duration::from_secs(2)));
    assert!(
        !matches!(refused, Ok(Ok(Some(_)))),
        "a plaintext actor got an answer"
    );
    // Another run's CA (the actor cannot trust the router), or a certificate of another CA
    // (the router cannot trust the actor): the actor ends with an error that names the
    // refusal and its files, instead of retrying for ever.
    // Over TCP (tls/) and inside QUIC (quic/) alike.
    let other = tls(&theirs, "robot-2");
    let ca = tls(&ours, "robot-1").ca;
    let cases = [(&other.ca, "invalid peer certificate"), (&ca, "alert")];
    for (to, (ca, refusal)) in [&endpoint, &quic]
        .into_iter()
        .flat_map(|e| cases.map(|c| (e, c)))
    {
        let started = Instant::now();
        let out = apex_tests::run_bin(
            "apex-actor",
            &[
                "--connect",
                to,
                "--run-id",
                &id,
                "--run-dir",
                dir.path().join("a2").to_str().unwrap(),
                "--ca",
                ca.to_str().unwrap(),
                "--cert",
                other.cert.to_str().unwrap(),
                "--key",
                other.key.to_str().unwrap(),
            ],
            Duration::from_secs(30),
        );
        let err = text(&out.stderr);
        // The status a supervisor does not restart (systemd's RestartPreventExitStatus).
        assert_eq!(out.status.code(), Some(78), "{err}");
        assert!(
            err.contains(&format!("TLS handshake with {to}")) && err.contains(refusal),
            "{err}"
        );
        assert!(err.contains(ca.to_str().unwrap()), "{err}");
        assert!(started.elapsed() < Duration::from_secs(20), "{err}");
    }
    // No certificate at all for a tls/ or quic/ endpoint: refused before connecting.
    for to in [&endpoint, &quic] {
        let out = apex_tests::run_bin(
            "apex-actor",
            &["--connect", to, "--run-id", &id],
            Duration::from_secs(30),
        );
        let err = text(&out.stderr);
        assert!(!out.status.success());
        assert!(err.contains(&format!("{to} needs --ca")), "{err}");
    }
    // Only the good actor's question reached the replay: nobody else was even refused.
    let page = fetch(addr, "/metrics").unwrap();
    for (metric, n) in [
        ("apex_replay_joins_refused_total", 0.0),
        ("apex_replay_actor_hellos_total", 0.0),
    ] {
        assert_eq!(scrape_value(&page, metric), Some(n), "{page}");
    }
    assert!(server.terminate(Duration::from_secs(10)).is_some());
}

#[test]
fn an_actor_with_a_valid_certificate_may_not_publish_weights_or_read_transitions() {
    let dir = tempfile::tempdir().unwrap();
    let certs_dir = dir.path().join("certs");
    certs(&certs_dir, &["learner", "robot-1", "robot-2"]);
    let endpoint = format!("tls/127.0.0.1:{}", free_port());
    let id = test_run_id("acl");
    let run = RunId::new(&id).unwrap();
    let (mut server, addr) = tls_replay(dir.path(), &id, &[&endpoint], &certs_dir);
    let remote = |name: &str, actor: u32| {
        let cfg = TransportConfig {
            tls: Some(tls(&certs_dir, name)),
            ..Default::default()
        };
        let link = wait_for("a TLS session", Duration::from_secs(30), || {
            Link::remote(&run, &cfg, std::slice::from_ref(&endpoint)).ok()
        });
        // Up once the join question is answered.
        wait_for("the join answer", Duration::from_secs(30), || {
            let hello = actor_hello(run.hash(), actor, 0);
            link.ask(Service::Join, &hello, Duration::from_secs(2))
                .ok()
                .flatten()
        });
        link
    };
    let (honest, intruder) = (remote("robot-1", 7), remote("robot-2", 8));
    // The learner's side, on the replay's host: the replay relays its weights.
    let learner = Link::new(&run, &TransportConfig::default(), "acl-test-learner").unwrap();
    let weights_in = honest.receiver(Service::Weights).unwrap();
    let transitions_out = honest.sender(Service::Transitions).unwrap();
    let (real, fake) = (
        learner.sender(Service::Weights).unwrap(),
        intruder.sender(Service::Weights).unwrap(),
    );
    // Its subscription to transitions (its own name's: another's never meet a subscriber of
    // its session) is refused too, and counted below.
    let _peek = intruder.receiver(Service::Transitions).unwrap();
    // Serving weights is publishing them when actors pull: its queryable must be refused too.
    let _served = intruder
        .serve(Service::Weights, |_, _| {
            Ok(b"weights of an intruder".to_vec())
        })
        .unwrap();
    let (mut got_real, mut got_fake) = (0, 0);
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(20)
        && (got_real < 5 || start.elapsed() < Duration::from_secs(3))
    {
        real.send(b"weights of the learner").unwrap();
        fake.send(b"weights of an intruder").unwrap();
        transitions_out.send(b"an actor's transitions").unwrap();
        std::thread::sleep(Duration::from_millis(100));
        weights_in
            .drain(|b| match b {
                b"weights of the learner" => got_real += 1,
                _ => got_fake += 1,
            })
            .unwrap();
    }
    // The learner's weights reach the actor, so the path works; the intruder's never do.
    assert!(got_real >= 5, "the learner's weights did not arrive");
    assert_eq!(got_fake, 0, "an actor published weights");
    // Its subscription and its queryable are refused and counted (its puts may not even
    // leave its host: no one subscribes to weights).
    wait_for(
        "the intruder's refusals to be counted",
        Duration::from_secs(20),
        || {
            let page = fetch(addr, "/metrics").ok()?;
            (scrape_value(&page, "apex_replay_acl_denied_total")? >= 2.0).then_some(())
        },
    );
    assert!(server.terminate(Duration::from_secs(10)).is_some());
    let log = std::fs::read_to_string(dir.path().join("replay.log")).unwrap();
    assert!(
        log.contains("access control denied a peer") && log.contains("robot-2"),
        "the refusal names the peer: {log}"
    );
    assert!(
        !log.contains("robot-1"),
        "the honest actor was refused: {log}"
    );
}
