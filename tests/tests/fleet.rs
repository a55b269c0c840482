//! One identity per robot, over mutual TLS on loopback: a certificate acts only as the actors it
//! joined as, and a second process cannot take an actor id whose holder is alive.

use apex_proto::wire::{Heartbeat, Hello, IN_USE, Role, TransitionBatch};
use apex_proto::{RunId, RunSpec, Service, Transitions};
use apex_telemetry::{fetch, scrape_value};
use apex_tests::{
    Child, actor_hello, bin, certs, free_port, read_json, test_run_id, tls_files as files, wait_for,
};
use apex_transport::{Link, TlsFiles, TransportConfig, TransportError};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const TARGET: f64 = -250.0;

fn tls_flags(t: &TlsFiles) -> Vec<String> {
    [("--ca", &t.ca), ("--cert", &t.cert), ("--key", &t.key)]
        .into_iter()
        .flat_map(|(f, p)| [f.to_string(), p.display().to_string()])
        .collect()
}

/// `apex train` with no actors of its own, listening on `endpoint` with the router's
/// certificate of `certs`, in `dir/run` (its log `dir/train.log`), `extra` flags after its own.
fn train(dir: &Path, endpoint: &str, id: &str, certs: &Path, extra: &[&str]) -> Child {
    Child::spawn(
        Command::new(apex_tests::apex_bin())
            .args(["train", "--actors", "0", "--quiet", "--listen", endpoint])
            .args(["--run-id", id])
            .args(tls_flags(&files(certs, "learner")))
            .args(extra)
            .arg("--run-dir")
            .arg(dir.join("run"))
            .env("RUST_LOG", "warn")
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(dir.join("train.log")).unwrap()),
    )
}

/// `apex-actor` with `cert`'s files as actor `id`, its log in `dir/<log>.log`.
fn actor(dir: &Path, endpoint: &str, run_id: &str, id: u32, cert: &TlsFiles, log: &str) -> Child {
    let file = std::fs::File::create(dir.join(format!("{log}.log"))).unwrap();
    Child::spawn(
        Command::new(bin("apex-actor"))
            .args(["--connect", endpoint, "--run-id", run_id])
            .args(["--actor-id", &id.to_string()])
            .args(tls_flags(cert))
            .arg("--run-dir")
            .arg(dir.join(log))
            .env("RUST_LOG", "info")
            .stdout(Stdio::null())
            .stderr(file),
    )
}

fn wait_exit(child: &mut Child, limit: Duration) -> std::process::ExitStatus {
    wait_for("the process to exit", limit, || {
        child.0.try_wait().ok().flatten()
    })
}

#[test]
fn a_certificate_cannot_act_as_another_robots_actor_nor_a_second_process_as_a_live_one() {
    let dir = tempfile::tempdir().unwrap();
    let (c, run_dir) = (dir.path().join("certs"), dir.path().join("run"));
    certs(&c, &["learner", "robot-1", "robot-2"]);
    let endpoint = format!("tls/127.0.0.1:{}", free_port());
    let id = test_run_id("fleet");
    let run = RunId::new(&id).unwrap();
    let mut launcher = train(dir.path(), &endpoint, &id, &c, &[]);
    let mut honest = actor(
        dir.path(),
        &endpoint,
        &id,
        200,
        &files(&c, "robot-2"),
        "honest",
    );
    let honest_log = || std::fs::read_to_string(dir.path().join("honest.log")).unwrap_or_default();
    wait_for("robot-2's actor to join", Duration::from_secs(120), || {
        honest_log().contains("actor connected").then_some(())
    });
    let replay = wait_for("the replay's metrics", Duration::from_secs(30), || {
        apex_process::endpoint(&run_dir, "replay")
    });

    // robot-1's certificate, acting as robot-2's actor 200 by hand: its join question is refused
    // naming the holder...
    let hostile = TransportConfig {
        tls: Some(files(&c, "robot-1")),
        ..Default::default()
    };
    let link = Link::remote(&run, &hostile, std::slice::from_ref(&endpoint)).unwrap();
    let why = wait_for(
        "the join question's refusal",
        Duration::from_secs(30),
        || match link.ask(
            Service::Join,
            &actor_hello(run.hash(), 200, 0),
            Duration::from_secs(2),
        ) {
            Err(TransportError::Refused(why)) => Some(why),
            _ => None,
        },
    );
    assert!(
        why.starts_with(IN_USE) && why.contains("actor 200 is robot-2"),
        "{why}"
    );
    assert!(why.contains("robot-1 on host"), "{why}");
    // ...and what it sends without asking (a hello with the run's env, batches that would be
    // next in a new stream, heartbeats) is refused and counted, as are heartbeats of 1,000
    // made-up ids, which nobody holds.
    let spec: RunSpec =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("spec.json")).unwrap()).unwrap();
    let (obs_dim, act_dim) = (spec.obs_dim(), spec.act_dim());
    let (control, transitions) = (
        link.sender(Service::Control).unwrap(),
        link.sender(Service::Transitions).unwrap(),
    );
    let mut buf = Vec::new();
    Hello {
        role: Role::Actor,
        id: 200,
        pid: 4242,
        spec_hash: spec.hash(),
        net_hash: 0,
        stream: 77,
        spec_json: String::new(),
        host: "intruder".into(),
    }
    .encode(run.hash(), &mut buf);
    let hello = buf.clone();
    let n = 64;
    let (obs, action, reward) = (vec![0.0; n * obs_dim], vec![0.0; n * act_dim], vec![0.0; n]);
    let flags = vec![0u8; n];
    let sent = Instant::now();
    let mut seq = 0;
    while sent.elapsed() < Duration::from_secs(5) {
        control.send(&hello).unwrap();
        for _ in 0..10 {
            TransitionBatch {
                actor: 200,
                stream: 77,
                seq,
                rows: Transitions {
                    obs: &obs,
                    action: &action,
                    reward: &reward,
                    next_obs: &obs,
                    terminated: &flags,
                    truncated: &flags,
                },
                priority: None,
            }
            .encode(run.hash(), obs_dim, act_dim, &mut buf)
            .unwrap();
            transitions.send(&buf).unwrap();
            seq += 1;
        }
        for actor in std::iter::once(200).chain(1000..2000) {
            Heartbeat {
                actor,
                seq: 0,
                env_steps: 0,
                weight_version: 0,
                sent_us: 0,
                rtt_us: 0,
                bytes_in: 0,
                spooled: 0,
                reconnects: 0,
            }
            .encode(run.hash(), &mut buf);
            control.send(&buf).unwrap();
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    let page = wait_for(
        "the refusals to be counted",
        Duration::from_secs(20),
        || {
            let page = fetch(replay, "/metrics").ok()?;
            let refused = |service: &str| {
                let series = format!(
                    "apex_replay_rejected_total{{service=\"{service}\",reason=\"not_its_actor\"}}"
                );
                scrape_value(&page, &series).unwrap_or(0.0)
            };
            let unclaimed = scrape_value(&page, "apex_replay_unclaimed_total").unwrap_or(0.0);
            (refused("transitions") >= 10.0 && refused("control") >= 10.0 && unclaimed >= 100.0)
                .then_some(page)
        },
    );
    // No series of a made-up id: per-actor state comes only with a hello that was accepted.
    assert!(!page.contains("actor=\"1000\""), "{page}");
    drop((control, transitions, link));

    // robot-2's own certificate in a second process as 200: asks again while the holder acts
    // (a restarted actor's old process may not have timed out yet), then gives up for good.
    let started = Instant::now();
    let mut twin = actor(
        dir.path(),
        &endpoint,
        &id,
        200,
        &files(&c, "robot-2"),
        "twin",
    );
    let status = wait_exit(&mut twin, Duration::from_secs(60));
    let log = std::fs::read_to_string(dir.path().join("twin.log")).unwrap();
    assert_eq!(status.code(), Some(78), "{log}");
    assert!(started.elapsed() >= Duration::from_secs(10), "{log}");
    let holder = format!(
        "robot-2 on host {:?} (pid {})",
        apex_proto::wire::hostname(),
        honest.0.id()
    );
    assert!(
        log.contains(&holder) && log.contains(&format!("(pid {})", twin.0.id())),
        "{log}"
    );

    // The run went on as if neither were there.
    let status = wait_exit(&mut launcher, Duration::from_secs(600));
    let train_log = std::fs::read_to_string(dir.path().join("train.log")).unwrap();
    assert!(status.success(), "{train_log}");
    assert!(
        wait_exit(&mut honest, Duration::from_secs(30)).success(),
        "{}",
        honest_log()
    );
    let best = read_json(&run_dir, "summary.json")["best_eval_return"]
        .as_f64()
        .unwrap();
    assert!(
        best >= TARGET,
        "best eval return {best} < {TARGET}: {train_log}"
    );
    let stats = read_json(&run_dir, "replay-stats.json");
    for (key, n) in [
        ("stream_gaps", 0),
        ("stream_duplicates", 0),
        ("actor_hellos", 1),
    ] {
        assert_eq!(stats[key], n, "{key}: {stats}");
    }
    let own = read_json(&dir.path().join("honest"), "actor-200.json");
    for key in ["resent", "reconnects", "dropped"] {
        assert_eq!(own[key], 0, "{key}: {own}");
    }
}

/// `apex certs request NAME` in `dir/NAME`, signed by the CA of `certs` for `valid` (replacing the
/// certificate signed before with `renew`), and the CA's and the new certificate put in the
/// robot's directory, each file whole.
fn signed(dir: &Path, certs: &Path, name: &str, valid: &str, renew: bool) -> TlsFiles {
    let (robot, d) = (dir.join(name), |p: &Path| p.to_str().unwrap().to_string());
    let csr = robot.join(format!("{name}.csr"));
    let mut calls = vec![];
    if !renew {
        calls.push(vec![
            "certs".to_string(),
            "request".into(),
            name.into(),
            "--dir".into(),
            d(&robot),
        ]);
    }
    let mut sign = vec![
        "certs".to_string(),
        "sign".into(),
        d(&csr),
        "--dir".into(),
        d(certs),
    ];
    sign.extend(["--valid-for".into(), valid.into()]);
    if renew {
        sign.push("--renew".into());
    }
    calls.push(sign);
    for args in calls {
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let out = apex_tests::apex(&args, Duration::from_secs(30));
        assert!(out.status.success(), "{}", apex_tests::text(&out.stderr));
    }
    for f in ["ca.pem".to_string(), format!("{name}.pem")] {
        let tmp = robot.join(format!("{f}.tmp"));
        std::fs::copy(certs.join(&f), &tmp).unwrap();
        std::fs::rename(&tmp, robot.join(&f)).unwrap();
    }
    files(&robot, name)
}

#[test]
fn a_short_lived_certificate_renewed_in_place_keeps_its_actor_and_one_left_to_expire_is_locked_out()
{
    let dir = tempfile::tempdir().unwrap();
    let (c, run_dir) = (dir.path().join("certs"), dir.path().join("run"));
    certs(&c, &["learner"]);
    let (renewed, expiring) = (
        signed(dir.path(), &c, "robot-5", "40s", false),
        signed(dir.path(), &c, "robot-6", "40s", false),
    );
    let issued = Instant::now();
    let endpoint = format!("tls/127.0.0.1:{}", free_port());
    let id = test_run_id("renew");
    let mut launcher = train(dir.path(), &endpoint, &id, &c, &["--steps", "25000"]);
    let mut kept = actor(dir.path(), &endpoint, &id, 500, &renewed, "robot-5");
    let _left = actor(dir.path(), &endpoint, &id, 600, &expiring, "robot-6");
    let log = |name: &str| {
        std::fs::read_to_string(dir.path().join(format!("{name}.log"))).unwrap_or_default()
    };
    wait_for("both actors to join", Duration::from_secs(60), || {
        (log("robot-5").contains("actor connected") && log("robot-6").contains("actor connected"))
            .then_some(())
    });
    // robot-5 renews while it acts: the same key, a certificate for an hour, in place.
    signed(dir.path(), &c, "robot-5", "1h", true);
    let replay = wait_for("the replay's metrics", Duration::from_secs(30), || {
        apex_process::endpoint(&run_dir, "replay")
    });
    let up = |page: &str, actor: u32| {
        scrape_value(page, &format!("apex_actor_link_up{{actor=\"{actor}\"}}"))
    };
    // Past the first certificates' 40 s: the router let both links go; robot-5 came back with
    // its new certificate, robot-6's old one is refused at every try.
    let page = wait_for(
        "robot-6's lease to run out",
        Duration::from_secs(120),
        || {
            let page = fetch(replay, "/metrics").ok()?;
            (issued.elapsed() > Duration::from_secs(40) && up(&page, 600) == Some(0.0))
                .then_some(page)
        },
    );
    assert_eq!(up(&page, 500), Some(1.0), "{page}");
    // Later, once robot-5 has sent more (it acts on), robot-6 is still out.
    let sent = |page: &str| {
        let series = "apex_actor_link_bytes_total{actor=\"500\",direction=\"out\"}";
        scrape_value(page, series).unwrap_or(0.0)
    };
    let before = sent(&page);
    let page = wait_for("robot-5 to send more", Duration::from_secs(60), || {
        let page = fetch(replay, "/metrics").ok()?;
        (sent(&page) > before).then_some(page)
    });
    assert_eq!(
        (up(&page, 500), up(&page, 600)),
        (Some(1.0), Some(0.0)),
        "{page}"
    );
    let status = wait_exit(&mut launcher, Duration::from_secs(600));
    assert!(status.success(), "{}", log("train"));
    assert!(
        wait_exit(&mut kept, Duration::from_secs(30)).success(),
        "{}",
        log("robot-5")
    );
}
