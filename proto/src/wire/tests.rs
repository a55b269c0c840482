use super::*;

const RUN: u64 = 0x1234;
const EXPECT: Expect = Expect {
    run: RUN,
    obs_dim: 3,
    act_dim: 1,
};

/// A batch's columns, owned so that a test can spoil one.
#[derive(Clone)]
struct Columns {
    obs: Vec<f32>,
    action: Vec<f32>,
    reward: Vec<f32>,
    next_obs: Vec<f32>,
    terminated: Vec<u8>,
    truncated: Vec<u8>,
    priority: Option<Vec<f32>>,
}

impl Columns {
    fn batch(&self) -> TransitionBatch<'_> {
        TransitionBatch {
            actor: 7,
            stream: 5,
            seq: 42,
            rows: crate::Transitions {
                obs: &self.obs,
                action: &self.action,
                reward: &self.reward,
                next_obs: &self.next_obs,
                terminated: &self.terminated,
                truncated: &self.truncated,
            },
            priority: self.priority.as_deref(),
        }
    }
}

fn batch(n: usize, with_priority: bool) -> Columns {
    let f = |k: usize, w: usize| (0..k * w).map(|i| i as f32 * 0.5 - 1.0).collect::<Vec<_>>();
    Columns {
        obs: f(n, 3),
        action: f(n, 1),
        reward: f(n, 1),
        next_obs: f(n, 3),
        terminated: (0..n).map(|i| (i % 3 == 0) as u8).collect(),
        truncated: (0..n).map(|i| (i % 5 == 0) as u8).collect(),
        priority: with_priority.then(|| (0..n).map(|i| i as f32).collect()),
    }
}

fn encoded(b: &Columns) -> Vec<u8> {
    let mut buf = Vec::new();
    b.batch().encode(RUN, 3, 1, &mut buf).unwrap();
    buf
}

/// xorshift64*: the tests' own deterministic bytes.
fn noise(seed: u64) -> impl FnMut() -> u64 {
    let mut x = seed.max(1);
    move || {
        x ^= x >> 12;
        x ^= x << 25;
        x ^= x >> 27;
        x.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
}

#[test]
fn every_message_round_trips() {
    for p in [false, true] {
        let b = batch(5, p);
        let bytes = encoded(&b);
        assert_eq!(
            TransitionBatch::view(&bytes, &EXPECT).unwrap().batch(),
            b.batch()
        );
        assert_eq!(TransitionBatch::rows_in(&bytes), 5);
        // The most a batch of 5 takes: exactly its length with priorities.
        let most = TransitionBatch::encoded_len(5, 3, 1);
        assert!(bytes.len() == most || (!p && bytes.len() == most - 4 * 5));
    }
    let mut buf = Vec::new();
    let w = WeightSnapshot {
        version: 9,
        config_hash: 77,
        safetensors: vec![1, 2, 3],
        eval: None,
    };
    w.encode(RUN, &mut buf);
    assert_eq!(WeightSnapshot::decode(&buf, RUN, Some(77)).unwrap(), w);
    // With the evaluation an actor is to run, and one no actor could run.
    let ordered = WeightSnapshot {
        eval: Some(EvalOrder {
            id: 4,
            episodes: 10,
            seed: u64::MAX,
        }),
        ..w.clone()
    };
    let mut with_order = Vec::new();
    ordered.encode(RUN, &mut with_order);
    assert_eq!(
        WeightSnapshot::decode(&with_order, RUN, None).unwrap(),
        ordered
    );
    let episodes = with_order.len() - 12;
    with_order[episodes..episodes + 4].copy_from_slice(&0u32.to_le_bytes());
    assert_eq!(
        WeightSnapshot::decode(&with_order, RUN, None).unwrap_err(),
        WireError::Insane {
            field: "eval episodes",
            value: 0
        }
    );
    let report = EvalReport {
        actor: 3,
        id: 4,
        version: 9,
        returns: vec![-150.5, -120.25],
        lengths: vec![200, 200],
    };
    let mut r = Vec::new();
    report.encode(RUN, &mut r).unwrap();
    assert_eq!(EvalReport::decode(&r, RUN).unwrap(), report);
    r[HEADER_LEN + 20..HEADER_LEN + 28].copy_from_slice(&f64::NAN.to_le_bytes());
    assert_eq!(
        EvalReport::decode(&r, RUN).unwrap_err(),
        WireError::NotFinite {
            field: "returns",
            index: 0
        }
    );
    assert_eq!(WeightSnapshot::decode(&buf, RUN, None).unwrap(), w);
    assert_eq!(
        WeightSnapshot::decode(&buf, RUN, Some(78)).unwrap_err(),
        WireError::OtherSpec {
            what: "networks",
            expected: 78,
            got: 77
        }
    );
    let u = PriorityUpdate {
        seq: 3,
        grad_step: 30,
        keys: vec![1, u64::MAX],
        priorities: vec![0.5, 0.0],
    };
    u.encode(RUN, &mut buf).unwrap();
    assert_eq!(PriorityUpdate::decode(&buf, RUN).unwrap(), u);
    let q = SampleRequest {
        seq: 4,
        batch_size: 256,
        batches: 2,
        draw: crate::Draw::Update,
    };
    q.encode(RUN, &mut buf);
    assert_eq!(SampleRequest::decode(&buf, RUN).unwrap(), q);
    let s = SampleReply {
        seq: 4,
        sample: crate::PrioritizedBatch {
            batch: crate::Batch {
                n: 2,
                obs: vec![0.0; 6],
                action: vec![0.1, 0.2],
                reward: vec![-1.0, 2.0],
                next_obs: vec![1.0; 6],
                done: vec![0.0, 1.0],
            },
            keys: vec![10, 11],
            weights: vec![1.0, 0.5],
            beta: 0.4,
        },
    };
    s.encode(RUN, 3, 1, &mut buf).unwrap();
    assert_eq!(SampleReply::decode(&buf, &EXPECT).unwrap(), s);
    let h = Hello {
        role: Role::Actor,
        id: 2,
        pid: 999,
        spec_hash: 5,
        net_hash: 6,
        stream: 1,
        spec_json: "{\"env_id\":\"ext:arm\"}".into(),
        host: "robot-pc".into(),
    };
    h.encode(RUN, &mut buf);
    assert_eq!(Hello::decode(&buf, RUN).unwrap(), h);
    // A host name past the limit is refused, naming the field.
    let long = Hello {
        host: "x".repeat(MAX_HOST + 1),
        ..h.clone()
    };
    long.encode(RUN, &mut buf);
    assert!(matches!(
        Hello::decode(&buf, RUN),
        Err(WireError::Insane { field: "host", .. })
    ));
    for change in [
        ActorChange::Joined,
        ActorChange::LinkDown,
        ActorChange::LinkBack,
    ] {
        let e = ActorEvent {
            actor: 100,
            pid: 7,
            change,
            host: "robot-pc".into(),
        };
        e.encode(RUN, &mut buf);
        assert_eq!(ActorEvent::decode(&buf, RUN).unwrap(), e);
    }
    assert_eq!(h.check(5, Some(6)), Ok(()));
    assert_eq!(h.check(5, None), Ok(()));
    let env = h.check(4, Some(6)).unwrap_err();
    assert!(env.to_string().contains("env spec"), "{env}");
    let nets = h.check(5, Some(7)).unwrap_err();
    assert!(nets.to_string().contains("networks"), "{nets}");
    let hb = Heartbeat {
        actor: 2,
        seq: 8,
        env_steps: 1000,
        weight_version: 40,
        sent_us: 1_500_000,
        rtt_us: 800,
        bytes_in: 1 << 33,
        spooled: 12,
        reconnects: 2,
    };
    hb.encode(RUN, &mut buf);
    assert_eq!(Heartbeat::decode(&buf, RUN).unwrap(), hb);
    for p in [
        Progress::default(),
        Progress {
            env_steps: 9,
            grad_steps: 4,
            last_eval_return: Some(-150.5),
            best_eval_return: Some(-140.0),
        },
    ] {
        p.encode(RUN, &mut buf);
        assert_eq!(Progress::decode(&buf, RUN).unwrap(), p);
    }
    let info = RunInfo {
        spec_json: "{\"env_id\": \"Pendulum-v1\"}".into(),
        config_toml: "seed = 3\n".into(),
    };
    info.encode(RUN, &mut buf);
    assert_eq!(RunInfo::decode(&buf, RUN).unwrap(), info);
    // Not text: refused with the field's name.
    let at = HEADER_LEN + 4;
    buf[at] = 0xff;
    assert_eq!(
        RunInfo::decode(&buf, RUN).unwrap_err(),
        WireError::NotText { field: "spec_json" }
    );
    Stop.encode(RUN, &mut buf);
    assert_eq!(Stop::decode(&buf, RUN).unwrap(), Stop);
    let ack = Ack {
        actor: 3,
        stream: 9,
        next: 17,
        resend: true,
        echo: 1_500_000,
        evaluates: true,
    };
    ack.encode(RUN, &mut buf);
    assert_eq!(Ack::decode(&buf, RUN).unwrap(), ack);
    let flags = HEADER_LEN + 4;
    buf[flags] = 4;
    assert_eq!(
        Ack::decode(&buf, RUN).unwrap_err(),
        WireError::Insane {
            field: "flags",
            value: 4
        }
    );
    let status = ReplayStatus {
        incarnation: 0xdead_beef,
        inserted: 1234,
        size: 1000,
    };
    status.encode(RUN, &mut buf);
    assert_eq!(ReplayStatus::decode(&buf, RUN).unwrap(), status);
}

#[test]
fn wrong_run_dims_and_kinds_are_named() {
    let bytes = encoded(&batch(4, false));
    let other_run = Expect { run: 1, ..EXPECT };
    assert!(matches!(
        TransitionBatch::view(&bytes, &other_run),
        Err(WireError::WrongRun { .. })
    ));
    let wide = Expect {
        obs_dim: 4,
        ..EXPECT
    };
    assert_eq!(
        TransitionBatch::view(&bytes, &wide).unwrap_err(),
        WireError::WrongDim {
            field: "obs_dim",
            expected: 4,
            got: 3
        }
    );
    assert!(matches!(
        PriorityUpdate::decode(&bytes, RUN),
        Err(WireError::WrongKind {
            expected: Kind::Priorities,
            got: Kind::Transitions
        })
    ));
    // A sender cannot build a batch whose columns disagree.
    let mut bad = batch(4, false);
    bad.action.pop();
    let err = bad.batch().encode(RUN, 3, 1, &mut Vec::new()).unwrap_err();
    assert!(err.to_string().contains("action"), "{err}");
}

#[test]
fn nan_and_bad_flags_are_refused() {
    let mut b = batch(4, true);
    b.next_obs[5] = f32::NAN;
    assert_eq!(
        TransitionBatch::view(&encoded(&b), &EXPECT).unwrap_err(),
        WireError::NotFinite {
            field: "next_obs",
            index: 5
        }
    );
    // Either infinity, anywhere in a column longer than the checker's chunks.
    for (bad, index) in [
        (f32::INFINITY, 0),
        (f32::NEG_INFINITY, 4097),
        (f32::NAN, 4999),
    ] {
        let mut b = batch(2000, false);
        b.obs[index] = bad;
        assert_eq!(
            TransitionBatch::view(&encoded(&b), &EXPECT).unwrap_err(),
            WireError::NotFinite {
                field: "obs",
                index
            }
        );
    }
    let mut b = batch(4, true);
    b.priority.as_mut().unwrap()[2] = -1.0;
    assert_eq!(
        TransitionBatch::view(&encoded(&b), &EXPECT).unwrap_err(),
        WireError::Negative {
            field: "priority",
            index: 2
        }
    );
    let mut bytes = encoded(&batch(4, false));
    let last = bytes.len() - 1;
    bytes[last] = 2;
    assert!(matches!(
        TransitionBatch::view(&bytes, &EXPECT),
        Err(WireError::BadFlag {
            field: "truncated",
            index: 3,
            value: 2
        })
    ));
}

#[test]
fn a_huge_count_is_refused_before_allocating() {
    let mut bytes = encoded(&batch(2, false));
    bytes[HEADER_LEN..HEADER_LEN + 4].copy_from_slice(&u32::MAX.to_le_bytes());
    assert_eq!(
        TransitionBatch::view(&bytes, &EXPECT).unwrap_err(),
        WireError::Insane {
            field: "count",
            value: u32::MAX as u64
        }
    );
    bytes[HEADER_LEN..HEADER_LEN + 4].copy_from_slice(&1000u32.to_le_bytes());
    assert!(matches!(
        TransitionBatch::view(&bytes, &EXPECT),
        Err(WireError::TrailingBytes { .. })
    ));
}

#[test]
fn truncations_flips_and_noise_never_panic() {
    let good = encoded(&batch(6, true));
    for cut in 0..good.len() {
        assert!(
            TransitionBatch::view(&good[..cut], &EXPECT).is_err(),
            "prefix {cut}"
        );
    }
    let mut longer = good.clone();
    longer.push(0);
    assert!(TransitionBatch::view(&longer, &EXPECT).is_err());
    let mut rnd = noise(1);
    for _ in 0..20_000 {
        let mut m = good.clone();
        let i = rnd() as usize % m.len();
        m[i] ^= 1 << (rnd() % 8);
        // Either refused, or a valid batch of the same shape (a flipped value bit).
        if let Ok(b) = TransitionBatch::view(&m, &EXPECT) {
            assert_eq!(b.len(), 6);
        }
    }
    for len in [0, 1, 31, 32, 33, 44, 100, 4096] {
        for _ in 0..200 {
            let mut m: Vec<u8> = (0..len).map(|_| rnd() as u8).collect();
            if len >= 8 && rnd().is_multiple_of(2) {
                // Past the magic and version, to reach the body checks.
                m[..4].copy_from_slice(&MAGIC);
                m[4..6].copy_from_slice(&VERSION.to_le_bytes());
                m[6] = 1 + (rnd() % 13) as u8;
            }
            let _ = TransitionBatch::view(&m, &EXPECT);
            let _ = SampleReply::decode(&m, &EXPECT);
            let _ = PriorityUpdate::decode(&m, RUN);
            let _ = WeightSnapshot::decode(&m, RUN, None);
            let _ = SampleRequest::decode(&m, RUN);
            let _ = Hello::decode(&m, RUN);
            let _ = Heartbeat::decode(&m, RUN);
            let _ = RunInfo::decode(&m, RUN);
            let _ = Stop::decode(&m, RUN);
            let _ = Ack::decode(&m, RUN);
            let _ = ReplayStatus::decode(&m, RUN);
        }
    }
}

#[test]
fn run_hash_is_stable() {
    assert_eq!(run_hash("a"), crate::fnv1a(b"a"));
    assert_ne!(run_hash("run-1"), run_hash("run-2"));
}

#[test]
fn a_view_borrows_aligned_columns_and_copies_unaligned_ones() {
    let b = batch(5, true);
    let bytes = encoded(&b);
    // A buffer of u32s is 4-byte aligned (like a shared-memory sample): obs starts at byte 48.
    let mut words = vec![0u32; bytes.len() / 4 + 2];
    let aligned: &mut [u8] = bytemuck::cast_slice_mut(&mut words);
    aligned[..bytes.len()].copy_from_slice(&bytes);
    let view = TransitionBatch::view(&aligned[..bytes.len()], &EXPECT).unwrap();
    assert!(view.borrowed());
    assert_eq!(view.batch(), b.batch());
    // One byte off: every f32 column is misaligned and read by copying, to the same values.
    aligned[1..=bytes.len()].copy_from_slice(&bytes);
    let view = TransitionBatch::view(&aligned[1..=bytes.len()], &EXPECT).unwrap();
    assert!(!view.borrowed());
    assert_eq!(view.batch(), b.batch());
}
