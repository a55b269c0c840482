//! A learner host and two actor hosts, as network namespaces this test makes and removes: the
//! run learns Pendulum-v1 with every actor remote, over mutual TLS, one actor host's link is cut for 10 s and
//! restored, and the counts add up (what the actors collected is what the replay took, plus at
//! most what they counted as dropped or unacknowledged at the end; nothing inserted twice).
//! An actor host behind a narrow link still gets a large policy, and the actors of one host
//! behind its weights relay share one download of each policy.

use apex_tests::{Child, Hosts, apex, apex_bin, bin, read_json, test_run_id, text, wait_for};
use std::path::Path;
use std::process::Stdio;
use std::time::{Duration, Instant};

const TARGET: f64 = -250.0;
const PORT: u16 = 7447;

fn log_of(dir: &Path, name: &str) -> String {
    std::fs::read_to_string(dir.join(name)).unwrap_or_default()
}

/// Mutual TLS, as on a real network, in `dir/certs`: the learner's certificate names the
/// addresses the `hosts` actor hosts reach it at, and each actor host has its own, `robot-<i>`.
/// Returns the flags of a host's files by its name.
fn certs(dir: &Path, hosts: usize) -> impl Fn(&str) -> [String; 6] {
    let certs = dir.join("certs");
    let c = certs.to_str().unwrap();
    let mut learner = vec!["certs", "issue", "learner", "--router", "--dir", c];
    let addrs: Vec<String> = (1..=hosts).map(Hosts::learner_addr).collect();
    for a in &addrs {
        learner.extend(["--host", a.as_str()]);
    }
    let robots: Vec<String> = (1..=hosts).map(|i| format!("robot-{i}")).collect();
    let mut cmds = vec![vec!["certs", "init", "--dir", c], learner];
    cmds.extend(
        robots
            .iter()
            .map(|r| vec!["certs", "issue", r.as_str(), "--dir", c]),
    );
    for args in cmds {
        let out = apex(&args, Duration::from_secs(30));
        assert!(out.status.success(), "{}", text(&out.stderr));
    }
    move |name: &str| {
        let f = |ext: &str| certs.join(format!("{name}.{ext}")).display().to_string();
        [
            "--ca".to_string(),
            certs.join("ca.pem").display().to_string(),
            "--cert".to_string(),
            f("pem"),
            "--key".to_string(),
            f("key"),
        ]
    }
}

/// Waits for the run (its launcher) and then its actor (its log `dir/<actor_log>`) to end, both
/// with success.
fn both_end_well(dir: &Path, launcher: &mut Child, actor: &mut Child, actor_log: &str) {
    let status = wait_for("the run to finish", Duration::from_secs(600), || {
        launcher.0.try_wait().ok().flatten()
    });
    assert!(status.success(), "apex train: {}", log_of(dir, "train.log"));
    let status = wait_for("the actor to exit", Duration::from_secs(30), || {
        actor.0.try_wait().ok().flatten()
    });
    assert!(status.success(), "{}", log_of(dir, actor_log));
}

/// `apex train` on the learner's host with no actors of its own, listening for remote ones
/// over TLS, `extra` flags after its own; its output goes to `dir/train.log`.
fn learner(hosts: &Hosts, dir: &Path, id: &str, tls: [String; 6], extra: &[&str]) -> Child {
    Child::spawn(
        Hosts::command(&hosts.learner, &apex_bin())
            .args(["train", "--actors", "0", "--quiet"])
            .args(["--listen", &format!("tls/0.0.0.0:{PORT}"), "--run-id", id])
            .args(tls)
            .args(extra)
            .arg("--run-dir")
            .arg(dir.join("run"))
            .env("RUST_LOG", "warn")
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(dir.join("train.log")).unwrap()),
    )
}

#[test]
fn remote_actors_survive_a_cut_link_and_the_counts_add_up() {
    let hosts = Hosts::new("cut", 2);
    let dir = tempfile::tempdir().unwrap();
    let tls = certs(dir.path(), 2);
    let run = dir.path().join("run");
    let id = test_run_id("multi");
    let start = Instant::now();
    let mut launcher = learner(&hosts, dir.path(), &id, tls("learner"), &[]);
    let mut actors: Vec<Child> = hosts
        .actors
        .iter()
        .enumerate()
        .map(|(i, ns)| {
            let (i, log) = (i + 1, format!("actor-{}.log", i + 1));
            let endpoint = format!("tls/{}:{PORT}", Hosts::learner_addr(i));
            Child::spawn(
                Hosts::command(ns, &bin("apex-actor"))
                    .args(["--connect", &endpoint, "--run-id", &id])
                    .args(tls(&format!("robot-{i}")))
                    .args(["--actor-id", &(100 + i).to_string()])
                    .arg("--run-dir")
                    .arg(dir.path().join(format!("actor-{i}")))
                    .env("RUST_LOG", "info,apex_actor::outbox=debug")
                    .stdout(Stdio::null())
                    .stderr(std::fs::File::create(dir.path().join(log)).unwrap()),
            )
        })
        .collect();
    wait_for(
        "both actors to act with weights",
        Duration::from_secs(120),
        || {
            (1..=2)
                .all(|i| log_of(dir.path(), &format!("actor-{i}.log")).contains("first weights"))
                .then_some(())
        },
    );
    hosts.set_link(1, false);
    // Down until both sides have noticed: the actor took its link to be down and sent its
    // window again, the replay let the actor's lease run out.
    wait_for(
        "both sides to notice the cut",
        Duration::from_secs(120),
        || {
            let actor = log_of(dir.path(), "actor-1.log");
            let replay = log_of(&run, "logs/replay.log");
            let lease = |l: &str| l.contains("actor's link is down") && l.contains("actor=101");
            (actor.contains("the link is taken to be down")
                && actor.contains("sending the window again")
                && replay.lines().any(lease))
            .then_some(())
        },
    );
    hosts.set_link(1, true);
    let status = wait_for("the run to finish", Duration::from_secs(600), || {
        launcher.0.try_wait().ok().flatten()
    });
    let train_log = log_of(dir.path(), "train.log");
    assert!(status.success(), "apex train: {train_log}");
    let wall = start.elapsed();

    let mut collected = 0;
    let mut not_taken = 0;
    for (i, actor) in actors.iter_mut().enumerate() {
        let i = i + 1;
        let status = wait_for("the actor to exit", Duration::from_secs(30), || {
            actor.0.try_wait().ok().flatten()
        });
        let log = log_of(dir.path(), &format!("actor-{i}.log"));
        assert!(status.success(), "actor {i}: {log}");
        assert!(log.contains("the run is over"), "actor {i}: {log}");
        let s = read_json(
            &dir.path().join(format!("actor-{i}")),
            &format!("actor-{}.json", 100 + i),
        );
        collected += s["transitions_collected"].as_u64().unwrap();
        not_taken += s["dropped"].as_u64().unwrap() + s["unacknowledged"].as_u64().unwrap();
        if i == 1 {
            // The cut actor noticed the silence and sent its window again.
            assert!(s["resent"].as_u64().unwrap() > 0, "{s}");
            assert!(log.contains("sending the window again"), "{log}");
            // It took its link to be down, and saw it come back.
            assert!(log.contains("the link is taken to be down"), "{log}");
            assert!(log.contains("the replay answers again"), "{log}");
            assert!(s["reconnects"].as_u64().unwrap() >= 1, "{s}");
        }
    }
    let summary = read_json(&run, "summary.json");
    let best = summary["best_eval_return"]
        .as_f64()
        .expect("an evaluation ran");
    assert!(best >= TARGET, "best eval return {best} < {TARGET}");
    let stats = read_json(&run, "replay-stats.json");
    assert_eq!(stats["rejected"], 0, "{stats}");
    assert_eq!(stats["actor_hellos"], 2, "{stats}");
    // Every transition an actor collected was taken once, or is counted on its side (an ack
    // of the replay's very last batches can miss a stopping actor, so "not taken" is an upper
    // bound at the end).
    let received = stats["transitions_received"].as_u64().unwrap();
    assert!(received <= collected, "{received} > {collected}: {stats}");
    assert!(
        received + not_taken >= collected,
        "{received} + {not_taken} < {collected}: {stats}"
    );
    assert_eq!(stats["size"].as_u64().unwrap(), received, "{stats}");
    // The replay saw the cut actor's lease run out, and the run's output said so.
    let replay_log = log_of(&run, "logs/replay.log");
    assert!(
        replay_log.contains("actor's link is down") && replay_log.contains("actor=101"),
        "{replay_log}"
    );
    assert!(
        train_log
            .lines()
            .any(|l| l.contains("link down") && l.contains("actor=101")),
        "{train_log}"
    );
    // Access control let everything of the actors' part through, on real interfaces too.
    assert_eq!(stats["acl_denied"], 0, "{stats}");
    eprintln!(
        "two remote actor hosts, one cut for 10 s: best {best:.1} in {:.1} s; replay took {received} \
         of {collected} collected ({} duplicates and {} gaps dropped)",
        wall.as_secs_f64(),
        stats["stream_duplicates"],
        stats["stream_gaps"]
    );
}

/// An actor host behind a 12 Mbit/s link (`tbf` on both ends of its veth) still gets a 20 MB
/// policy, through the run's router as in a run (`apex bench broadcast --remote tls`). With
/// zenoh's default 5 s for a blocking message to enter a link's queue, the router closed that
/// link at every answer and the weights never arrived.
#[test]
fn an_actor_host_behind_a_12_mbit_link_still_gets_a_20_mb_policy() {
    let hosts = Hosts::new("narrow", 1);
    for (ns, dev) in [(&hosts.learner, "vA1"), (&hosts.actors[0], "vL")] {
        let tbf = ["rate", "12mbit", "burst", "64kb", "latency", "100ms"];
        let out = std::process::Command::new("ip")
            .args([
                "netns", "exec", ns, "tc", "qdisc", "add", "dev", dev, "root", "tbf",
            ])
            .args(tbf)
            .output()
            .unwrap();
        assert!(out.status.success(), "tc: {}", text(&out.stderr));
    }
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("bench.log");
    let mut bench = Child::spawn(
        Hosts::command(&hosts.learner, &apex_bin())
            .args(["bench", "broadcast", "--actors", "1", "--reps", "1"])
            .args(["--steps", "1", "--bytes", "20000000", "--remote", "tls"])
            .args([
                "--host",
                &Hosts::learner_addr(1),
                "--netns",
                &hosts.actors[0],
            ])
            .env("RUST_LOG", "warn")
            .stdout(std::fs::File::create(dir.path().join("bench.out")).unwrap())
            .stderr(std::fs::File::create(&log).unwrap()),
    );
    // Two snapshots (one to connect, one timed): ~25 s each at 12 Mbit/s.
    let status = wait_for("the weights to arrive", Duration::from_secs(150), || {
        bench.0.try_wait().ok().flatten()
    });
    let (out, err) = (
        log_of(dir.path(), "bench.out"),
        log_of(dir.path(), "bench.log"),
    );
    assert!(status.success(), "{out}\n{err}");
    let ms: f64 = out
        .split_whitespace()
        .nth(3)
        .and_then(|t| t.parse().ok())
        .unwrap_or_else(|| panic!("a RESULT line: {out}"));
    eprintln!("20 MB held after {ms:.0} ms over 12 Mbit/s");
    assert!(
        !err.contains("Closing transport"),
        "the router closed the link: {err}"
    );
}

/// Two actors on one remote host behind its weights relay (`apex-actor --relay`; the actors
/// `--via-relay`): both act with the learner's policy, the one that starts late gets it at
/// once, a relay killed with -9 and started again serves them again, and the run sends each
/// version to that host once, to the relay, not to each actor.
#[test]
fn the_actors_of_a_host_behind_its_relay_share_one_download_of_each_policy() {
    let hosts = Hosts::new("relay", 1);
    let dir = tempfile::tempdir().unwrap();
    let tls = certs(dir.path(), 1);
    let id = test_run_id("relay");
    let mut launcher = learner(&hosts, dir.path(), &id, tls("learner"), &[]);
    let endpoint = format!("tls/{}:{PORT}", Hosts::learner_addr(1));
    let on_host = |name: &str, args: &[&str]| {
        Child::spawn(
            Hosts::command(&hosts.actors[0], &bin("apex-actor"))
                .args(["--connect", &endpoint, "--run-id", &id])
                .args(tls("robot-1"))
                .args(args)
                .arg("--run-dir")
                .arg(dir.path().join(name))
                .env(
                    "RUST_LOG",
                    "info,apex_actor::relay=debug,apex_actor::process=debug",
                )
                .stdout(Stdio::null())
                .stderr(std::fs::File::create(dir.path().join(format!("{name}.log"))).unwrap()),
        )
    };
    let log = |name: &str| log_of(dir.path(), &format!("{name}.log"));
    let relayed = || {
        ["relay", "relay-2"]
            .iter()
            .map(|r| log(r).matches("weights relayed").count())
            .sum::<usize>()
    };
    let loaded = |name: &str| log(name).matches("weights loaded").count();
    let mut relay = on_host("relay", &["--relay"]);
    let mut first = on_host("actor-1", &["--via-relay", "--actor-id", "101"]);
    wait_for(
        "the first actor to act with weights",
        Duration::from_secs(120),
        || log("actor-1").contains("first weights").then_some(()),
    );
    // A late actor gets the relay's newest at once, not at the learner's next version.
    let mut late = on_host("actor-2", &["--via-relay", "--actor-id", "102"]);
    wait_for(
        "the late actor to act with weights",
        Duration::from_secs(30),
        || log("actor-2").contains("first weights").then_some(()),
    );
    // Versions that both actors had: each would have been downloaded twice without the relay.
    let before = relayed();
    wait_for("five more versions", Duration::from_secs(60), || {
        (relayed() >= before + 5).then_some(())
    });
    // The relay dies without a word; another takes its place, and both actors go on loading.
    relay.0.kill().unwrap();
    relay.0.wait().unwrap();
    let (one, two) = (loaded("actor-1"), loaded("actor-2"));
    let mut relay = on_host("relay-2", &["--relay"]);
    wait_for(
        "the actors to load the new relay's weights",
        Duration::from_secs(60),
        || (loaded("actor-1") >= one + 3 && loaded("actor-2") >= two + 3).then_some(()),
    );
    let status = launcher.terminate(Duration::from_secs(60));
    assert!(
        status.is_some_and(|s| s.success()),
        "apex train: {status:?} {}",
        log_of(dir.path(), "train.log")
    );
    for (name, child) in [
        ("relay-2", &mut relay),
        ("actor-1", &mut first),
        ("actor-2", &mut late),
    ] {
        let status = wait_for(
            "the run's end to reach the host",
            Duration::from_secs(30),
            || child.0.try_wait().ok().flatten(),
        );
        assert!(status.success(), "{name}: {}", log(name));
        assert!(
            log(name).contains("the run is over"),
            "{name}: {}",
            log(name)
        );
    }
    let stats = read_json(&dir.path().join("run"), "replay-stats.json");
    assert_eq!(stats["actor_hellos"], 2, "{stats}");
    assert!(
        stats["transitions_received"].as_u64().unwrap() > 0,
        "{stats}"
    );
    // One answer per version a relay got (and, at most, one the killed relay got but did not
    // publish and one in flight at the end); two actors that asked for themselves would have
    // had one each.
    let (answers, relayed) = (stats["weights_answers"].as_u64().unwrap(), relayed() as u64);
    assert!(
        (relayed..=relayed + 2).contains(&answers),
        "{answers} answers for {relayed} relayed versions: {stats}"
    );
    eprintln!("two actors behind one relay: {relayed} versions, {answers} downloads");
}

/// An env server of `apexrl` in network namespace `ns`: gymnasium's Pendulum-v1 × 4 as
/// `ext:NAME`, up once it is listed (shared memory is the host's, whichever namespace).
fn pendulum_server(ns: &str, name: &str, log: &Path) -> Child {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("python/serve_gym.py");
    let server = Child::spawn(
        std::process::Command::new("ip")
            .args(["netns", "exec", ns])
            .arg(apex_tests::python())
            .arg(script)
            .args([name, "Pendulum-v1", "4"])
            .env(
                "PYTHONPATH",
                Path::new(env!("CARGO_MANIFEST_DIR")).join("../python"),
            )
            .stdout(Stdio::null())
            .stderr(
                std::fs::File::options()
                    .create(true)
                    .append(true)
                    .open(log)
                    .unwrap(),
            ),
    );
    wait_for("the env server", Duration::from_secs(60), || {
        let servers = apex_transport::env_port::env_servers(name).ok()?;
        servers
            .iter()
            .any(|s| s.starts_with(&format!("{}-", server.0.id())))
            .then_some(())
    });
    server
}

#[test]
fn a_python_env_on_another_host_trains_over_tls_and_outlives_its_server_killed_mid_run() {
    let hosts = Hosts::new("ext", 1);
    let dir = tempfile::tempdir().unwrap();
    let tls = certs(dir.path(), 1);
    let (id, name) = (test_run_id("ext"), test_run_id("robot"));
    let env = format!("ext:{name}");
    let server_log = dir.path().join("server.log");
    let mut server = pendulum_server(&hosts.actors[0], &name, &server_log);
    // The learner's host has no such env: the run takes its spec from its actor.
    let steps = ["--env", env.as_str(), "--steps", "15000"];
    let mut launcher = learner(&hosts, dir.path(), &id, tls("learner"), &steps);
    let run = dir.path().join("run");
    let endpoint = format!("tls/{}:{PORT}", Hosts::learner_addr(1));
    let mut actor = Child::spawn(
        Hosts::command(&hosts.actors[0], &bin("apex-actor"))
            .args(["--connect", &endpoint, "--run-id", &id, "--env", &env])
            .args(tls("robot-1"))
            .args(["--actor-id", "101", "--run-dir"])
            .arg(dir.path().join("actor"))
            .env("RUST_LOG", "info")
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(dir.path().join("actor.log")).unwrap()),
    );
    let actor_log = || log_of(dir.path(), "actor.log");
    // Mid-run, the env server is killed and another started: the actor waits, and goes on.
    // (The replay's metrics are on the learner's host's loopback: the actor's log says it.)
    wait_for(
        "the run's second evaluation",
        Duration::from_secs(120),
        || {
            actor_log()
                .contains("evaluated actor=101 id=2")
                .then_some(())
        },
    );
    apex_tests::signal(server.0.id(), "-9");
    let _ = server.0.wait();
    wait_for("the actor to notice", Duration::from_secs(30), || {
        actor_log().contains("the env server is gone").then_some(())
    });
    let _again = pendulum_server(&hosts.actors[0], &name, &server_log);
    both_end_well(dir.path(), &mut launcher, &mut actor, "actor.log");
    let spec = read_json(&run, "spec.json");
    assert_eq!(spec["env_id"], env.as_str(), "{spec}");
    let summary = read_json(&run, "summary.json");
    assert_eq!(summary["evaluated_on"], "actor", "{summary}");
    let learner_log = log_of(&run, "logs/learner.log");
    assert!(!learner_log.contains("no actor reported"), "{learner_log}");
    let best = summary["best_eval_return"]
        .as_f64()
        .expect("an evaluation ran");
    assert!(
        best >= TARGET,
        "best eval return {best} < {TARGET}: {summary}"
    );
    // The accounts add up across the server's death: every transition the actor collected is
    // in the replay, or counted on its side.
    let s = read_json(&dir.path().join("actor"), "actor-101.json");
    assert_eq!(s["servers_lost"], 1, "{s}");
    let collected = s["transitions_collected"].as_u64().unwrap();
    let not_taken = s["dropped"].as_u64().unwrap() + s["unacknowledged"].as_u64().unwrap();
    let stats = read_json(&run, "replay-stats.json");
    let received = stats["transitions_received"].as_u64().unwrap();
    assert!(received <= collected, "{received} > {collected}: {stats}");
    assert!(received + not_taken >= collected, "{stats} {s}");
    assert_eq!(stats["acl_denied"], 0, "{stats}");
}

#[test]
fn an_actor_whose_first_join_question_meets_a_dead_link_waits_and_joins_when_it_is_back() {
    let hosts = Hosts::new("join", 1);
    let dir = tempfile::tempdir().unwrap();
    let tls = certs(dir.path(), 1);
    let run = dir.path().join("run");
    let id = test_run_id("join");
    let mut launcher = learner(&hosts, dir.path(), &id, tls("learner"), &[]);
    wait_for("the run's replay", Duration::from_secs(120), || {
        apex_process::endpoint(&run, "replay")
    });
    // The link is down from the actor's start (its session and its first join question) on,
    // for 8 s.
    hosts.set_link(1, false);
    let cut = Instant::now();
    let endpoint = format!("tls/{}:{PORT}", Hosts::learner_addr(1));
    let mut actor = Child::spawn(
        Hosts::command(&hosts.actors[0], &bin("apex-actor"))
            .args(["--connect", &endpoint, "--run-id", &id])
            .args(tls("robot-1"))
            .args(["--actor-id", "101"])
            .arg("--run-dir")
            .arg(dir.path().join("actor-1"))
            .env("RUST_LOG", "info")
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(dir.path().join("actor-1.log")).unwrap()),
    );
    wait_for("the actor to say it waits", Duration::from_secs(30), || {
        let log = log_of(dir.path(), "actor-1.log");
        log.contains("waiting for the replay of run").then_some(())
    });
    std::thread::sleep(Duration::from_secs(8).saturating_sub(cut.elapsed()));
    assert!(
        actor.0.try_wait().unwrap().is_none(),
        "{}",
        log_of(dir.path(), "actor-1.log")
    );
    hosts.set_link(1, true);
    wait_for("the actor to join", Duration::from_secs(60), || {
        log_of(dir.path(), "actor-1.log")
            .contains("joined the run")
            .then_some(())
    });
    both_end_well(dir.path(), &mut launcher, &mut actor, "actor-1.log");
}
