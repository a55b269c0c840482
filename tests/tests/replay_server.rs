//! The replay server as a real process: garbage, truncated, wrong-dimension, foreign and NaN
//! batches are rejected and counted by reason, it keeps serving, and what the learner samples
//! holds only the good data.

use apex_proto::wire::{
    Ack, Expect, Header, Heartbeat, PriorityUpdate, ReplayStatus, SampleReply, SampleRequest,
    TransitionBatch,
};
use apex_proto::{RunId, Service, Transitions};
use apex_telemetry::{fetch, scrape_value};
use apex_tests::{actor_hello, start_replay, test_run_id, wait_for};
use apex_transport::{Link, TransportConfig};
use std::time::{Duration, Instant};

/// `n` transitions with rewards `first, first + 1, …`, encoded for `run`.
fn encoded(n: usize, obs_dim: usize, first: f32, run: u64) -> Vec<u8> {
    let reward: Vec<f32> = (0..n).map(|i| first + i as f32).collect();
    encoded_with(n, obs_dim, &reward, run)
}

fn encoded_with(n: usize, obs_dim: usize, reward: &[f32], run: u64) -> Vec<u8> {
    let mut bytes = Vec::new();
    TransitionBatch {
        actor: 1,
        stream: 1,
        seq: 0,
        rows: Transitions {
            obs: &vec![0.5; n * obs_dim],
            action: &vec![0.1; n],
            reward,
            next_obs: &vec![0.25; n * obs_dim],
            terminated: &vec![0; n],
            truncated: &vec![0; n],
        },
        priority: None,
    }
    .encode(run, obs_dim, 1, &mut bytes)
    .unwrap();
    bytes
}

#[test]
fn an_actor_started_for_another_env_is_refused_with_its_transitions() {
    let dir = tempfile::tempdir().unwrap();
    let id = test_run_id("hello");
    let (mut server, addr) = start_replay(dir.path(), &id, "");
    let run = RunId::new(&id).unwrap();
    let link = Link::new(&run, &TransportConfig::default(), "test-actor").unwrap();
    let control = link.sender(Service::Control).unwrap();
    let tx = link.sender(Service::Transitions).unwrap();
    tx.wait_for_receivers(1, Duration::from_secs(10)).unwrap();
    control
        .wait_for_receivers(1, Duration::from_secs(10))
        .unwrap();
    let spec = apex_envs::make("Pendulum-v1").unwrap().spec().clone();
    let mut other = spec.clone();
    other.max_episode_steps = 1000;
    let hello = |spec_hash: u64| actor_hello(run.hash(), 1, spec_hash);
    let good = encoded(10, 3, 0.0, run.hash());
    let scrape = || fetch(addr, "/metrics").ok();
    let value = |page: &str, s: &str| scrape_value(page, s).unwrap_or(0.0);
    let refused = "apex_replay_rejected_total{service=\"control\",reason=\"other_spec\"}";
    let dropped = "apex_replay_rejected_total{service=\"transitions\",reason=\"other_spec\"}";
    // Started for another time limit: refused, and so is what it sends.
    control.send(&hello(other.hash())).unwrap();
    wait_for("the hello to be refused", Duration::from_secs(20), || {
        (value(&scrape()?, refused) >= 1.0).then_some(())
    });
    tx.send(&good).unwrap();
    wait_for("its batch to be dropped", Duration::from_secs(20), || {
        (value(&scrape()?, dropped) >= 1.0).then_some(())
    });
    // Restarted with the run's spec: accepted. Its stream goes on at batch 1.
    control.send(&hello(spec.hash())).unwrap();
    wait_for("the actor to be accepted", Duration::from_secs(20), || {
        (value(&scrape()?, "apex_replay_actor_hellos_total") >= 1.0).then_some(())
    });
    let mut next = good.clone();
    Header::restamp(&mut next, 1);
    tx.send(&next).unwrap();
    let page = wait_for("its batch to be taken", Duration::from_secs(20), || {
        let p = scrape()?;
        (value(&p, "apex_replay_transitions_received_total") >= 10.0).then_some(p)
    });
    assert_eq!(value(&page, dropped), 1.0, "{page}");
    let log = std::fs::read_to_string(dir.path().join("replay.log")).unwrap_or_default();
    assert!(log.contains("env spec differ"), "{log}");
    assert!(server.terminate(Duration::from_secs(10)).is_some());
}

#[test]
fn bad_batches_are_rejected_counted_and_never_sampled() {
    let dir = tempfile::tempdir().unwrap();
    let id = test_run_id("replay");
    let (mut server, addr) = start_replay(dir.path(), &id, "");

    let run = RunId::new(&id).unwrap();
    let link = Link::new(&run, &TransportConfig::default(), "test-actor").unwrap();
    let tx = link.sender(Service::Transitions).unwrap();
    tx.wait_for_receivers(1, Duration::from_secs(10)).unwrap();
    let good = encoded(10, 3, 0.0, run.hash());
    let wide = encoded(4, 4, 100.0, run.hash());
    let nan_bytes = encoded_with(4, 3, &[200.0, 201.0, f32::NAN, 203.0], run.hash());
    let foreign = encoded(4, 3, 300.0, run.hash() ^ 1);
    for bytes in [
        &b"garbage, not a message"[..],
        &good[..good.len() - 3],
        &wide,
        &nan_bytes,
        &foreign,
        &[],
        &good,
    ] {
        tx.send(bytes).unwrap();
    }

    let scrape = || fetch(addr, "/metrics").ok();
    let value = |page: &str, s: &str| scrape_value(page, s).unwrap_or(0.0);
    let rejected = |reason: &str| {
        format!("apex_replay_rejected_total{{service=\"transitions\",reason=\"{reason}\"}}")
    };
    let page = wait_for(
        "all seven batches to be handled",
        Duration::from_secs(20),
        || {
            let p = scrape()?;
            let handled = value(&p, "apex_replay_batches_received_total")
                + [
                    "bad_magic",
                    "length",
                    "truncated",
                    "wrong_dim",
                    "not_finite",
                    "wrong_run",
                ]
                .iter()
                .map(|r| value(&p, &rejected(r)))
                .sum::<f64>();
            (handled >= 7.0).then_some(p)
        },
    );
    assert_eq!(
        value(&page, "apex_replay_transitions_received_total"),
        10.0,
        "{page}"
    );
    assert_eq!(value(&page, &rejected("bad_magic")), 1.0, "{page}");
    assert_eq!(value(&page, &rejected("wrong_dim")), 1.0, "{page}");
    assert_eq!(value(&page, &rejected("not_finite")), 1.0, "{page}");
    assert_eq!(value(&page, &rejected("wrong_run")), 1.0, "{page}");
    // The cut-off batch and the empty message are both too short to be what they claim.
    assert_eq!(
        value(&page, &rejected("length")) + value(&page, &rejected("truncated")),
        2.0,
        "{page}"
    );

    // The learner's side: what it samples is the good batch only, all finite.
    let requests = link.sender(Service::SampleRequest).unwrap();
    let replies = link.receiver(Service::SampleReply).unwrap();
    let wake = link.wake(apex_proto::wire::Role::Learner).unwrap();
    requests
        .wait_for_receivers(1, Duration::from_secs(10))
        .unwrap();
    let mut buf = Vec::new();
    SampleRequest {
        seq: 7,
        batch_size: 8,
        batches: 3,
        draw: apex_proto::Draw::Update,
    }
    .encode(run.hash(), &mut buf);
    requests.send(&buf).unwrap();
    let expect = Expect {
        run: run.hash(),
        obs_dim: 3,
        act_dim: 1,
    };
    let mut got: Vec<SampleReply> = Vec::new();
    wait_for("three sampled minibatches", Duration::from_secs(20), || {
        let _ = wake.wait(Duration::from_millis(50));
        replies
            .drain(|b| got.push(SampleReply::decode(b, &expect).expect("a valid reply")))
            .unwrap();
        (got.len() >= 3).then_some(())
    });
    for r in &got {
        assert_eq!((r.seq, r.len()), (7, 8));
        assert!(
            r.sample
                .batch
                .reward
                .iter()
                .all(|&x| (0.0..10.0).contains(&x)),
            "{:?}",
            r.sample.batch.reward
        );
        assert!(r.sample.weights.iter().all(|w| w.is_finite() && *w > 0.0));
    }
    // Priorities for the sampled keys are applied.
    let priorities = link.sender(Service::Priorities).unwrap();
    priorities
        .wait_for_receivers(1, Duration::from_secs(10))
        .unwrap();
    let keys = got[0].sample.keys.clone();
    PriorityUpdate {
        seq: 1,
        grad_step: 1,
        priorities: vec![2.0; keys.len()],
        keys,
    }
    .encode(run.hash(), &mut buf)
    .unwrap();
    priorities.send(&buf).unwrap();
    wait_for("the priority update", Duration::from_secs(20), || {
        (value(&scrape()?, "apex_replay_priority_updates_total") >= 8.0).then_some(())
    });

    let status = server
        .terminate(Duration::from_secs(10))
        .expect("replay stops on SIGTERM");
    let log = std::fs::read_to_string(dir.path().join("replay.log")).unwrap_or_default();
    assert!(status.success(), "{status:?}; replay log:\n{log}");
}

#[test]
fn a_stream_is_taken_in_order_once_and_acknowledged() {
    let dir = tempfile::tempdir().unwrap();
    let id = test_run_id("stream");
    let (mut server, addr) = start_replay(dir.path(), &id, "");
    let run = RunId::new(&id).unwrap();
    let link = Link::new(&run, &TransportConfig::default(), "test-actor").unwrap();
    let tx = link.sender(Service::Transitions).unwrap();
    let acks = link.receiver(Service::Acks).unwrap();
    let statuses = link.receiver(Service::ReplayStatus).unwrap();
    tx.wait_for_receivers(1, Duration::from_secs(10)).unwrap();
    let numbered = |seq: u64| {
        let mut b = encoded(5, 3, seq as f32 * 10.0, run.hash());
        Header::restamp(&mut b, seq);
        b
    };
    // 0, 1, then 1 again (a re-send after a lost ack), then 3 (2 was lost), then 2 and 3.
    for seq in [0, 1, 1, 3, 2, 3] {
        tx.send(&numbered(seq)).unwrap();
    }
    let scrape = || fetch(addr, "/metrics").ok();
    let value = |page: &str, s: &str| scrape_value(page, s).unwrap_or(0.0);
    let page = wait_for("four batches taken", Duration::from_secs(20), || {
        let p = scrape()?;
        (value(&p, "apex_replay_transitions_received_total") >= 20.0).then_some(p)
    });
    assert_eq!(
        value(&page, "apex_replay_batches_received_total"),
        4.0,
        "{page}"
    );
    assert_eq!(
        value(&page, "apex_replay_stream_duplicates_total{actor=\"1\"}"),
        1.0,
        "{page}"
    );
    assert_eq!(
        value(&page, "apex_replay_stream_gaps_total{actor=\"1\"}"),
        1.0,
        "{page}"
    );
    // The replay says how far it got, and keeps saying it while nothing moves.
    let newest = wait_for("an ack of all four", Duration::from_secs(10), || {
        let mut last = None;
        acks.drain(|b| last = Ack::decode(b, run.hash()).ok())
            .ok()?;
        last.filter(|a| a.next == 4)
    });
    assert_eq!((newest.actor, newest.stream, newest.resend), (1, 1, false));
    assert_eq!(newest.echo, 0, "no heartbeat yet");
    // The replay's status counts what it took once, and keeps coming while nothing moves.
    let status = wait_for("a status of 20 taken", Duration::from_secs(10), || {
        let mut last = None;
        statuses
            .drain(|b| last = ReplayStatus::decode(b, run.hash()).ok())
            .ok()?;
        last.filter(|s| s.inserted == 20)
    });
    assert_eq!(status.size, 20);
    assert_ne!(status.incarnation, 0);

    // A heartbeat is answered at once with its clock (the actor times its round trip), its
    // report shows per actor, and when heartbeats stop the link is taken to be down.
    let control = link.sender(Service::Control).unwrap();
    control
        .wait_for_receivers(1, Duration::from_secs(10))
        .unwrap();
    let mut buf = Vec::new();
    Heartbeat {
        actor: 1,
        seq: 1,
        env_steps: 20,
        weight_version: 0,
        sent_us: 123_456,
        rtt_us: 2_500,
        bytes_in: 4096,
        spooled: 3,
        reconnects: 1,
    }
    .encode(run.hash(), &mut buf);
    control.send(&buf).unwrap();
    let sent = Instant::now();
    wait_for("the heartbeat's echo", Duration::from_secs(10), || {
        let mut echoed = false;
        acks.drain(|b| echoed |= Ack::decode(b, run.hash()).is_ok_and(|a| a.echo == 123_456))
            .ok()?;
        echoed.then_some(())
    });
    assert!(
        sent.elapsed() < Duration::from_millis(500),
        "{:?}",
        sent.elapsed()
    );
    let page = scrape().unwrap();
    let per_actor = |name: &str| value(&page, &format!("{name}{{actor=\"1\"}}"));
    assert_eq!(per_actor("apex_actor_link_up"), 1.0, "{page}");
    assert_eq!(per_actor("apex_actor_link_rtt_seconds"), 0.0025, "{page}");
    assert_eq!(per_actor("apex_actor_spool_batches"), 3.0, "{page}");
    assert_eq!(per_actor("apex_actor_link_reconnects_total"), 1.0, "{page}");
    assert_eq!(
        value(
            &page,
            "apex_actor_link_bytes_total{actor=\"1\",direction=\"in\"}"
        ),
        4096.0,
        "{page}"
    );
    // Six batches and the heartbeat, as the replay received them.
    assert!(
        value(
            &page,
            "apex_actor_link_bytes_total{actor=\"1\",direction=\"out\"}"
        ) > 6.0 * 5.0 * 4.0 * 3.0,
        "{page}"
    );
    wait_for("the lease to run out", Duration::from_secs(15), || {
        (value(&scrape()?, "apex_actor_link_up{actor=\"1\"}") == 0.0).then_some(())
    });
    assert!(server.terminate(Duration::from_secs(10)).is_some());
}
