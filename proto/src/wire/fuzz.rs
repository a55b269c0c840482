//! Every decoder against inputs an attacker or a broken peer could send: arbitrary bytes, a
//! valid header of each kind over an arbitrary body, and valid messages spoiled (bytes flipped,
//! cut short, grown); none may panic, and what decodes must be a message its encoder could
//! have written. The kept corpus (`proto/corpus/wire/*.bin`: malformed messages, one reason
//! each, named by their file) must be refused by every decoder.

use super::*;
use proptest::prelude::*;

const RUN: u64 = 0x1234;
const EXPECT: Expect = Expect {
    run: RUN,
    obs_dim: 3,
    act_dim: 1,
};

/// Runs every decoder on `bytes`; returns how many accepted it.
fn decode_all(bytes: &[u8]) -> usize {
    let ok = [
        Header::peek(bytes).is_ok(),
        TransitionBatch::view(bytes, &EXPECT).is_ok(),
        WeightSnapshot::decode(bytes, RUN, None).is_ok(),
        WeightSnapshot::view(bytes, RUN, None).is_ok(),
        PriorityUpdate::decode(bytes, RUN).is_ok(),
        SampleRequest::decode(bytes, RUN).is_ok(),
        SampleReply::decode(bytes, &EXPECT).is_ok(),
        Hello::decode(bytes, RUN).is_ok(),
        Heartbeat::decode(bytes, RUN).is_ok(),
        ActorEvent::decode(bytes, RUN).is_ok(),
        Progress::decode(bytes, RUN).is_ok(),
        RunInfo::decode(bytes, RUN).is_ok(),
        Stop::decode(bytes, RUN).is_ok(),
        Ack::decode(bytes, RUN).is_ok(),
        ReplayStatus::decode(bytes, RUN).is_ok(),
    ];
    // The header alone is not a message.
    ok[1..].iter().filter(|&&x| x).count()
}

fn header(kind: u8, seq: u64) -> Vec<u8> {
    let mut h = Vec::with_capacity(HEADER_LEN);
    h.extend_from_slice(&MAGIC);
    h.extend_from_slice(&VERSION.to_le_bytes());
    h.extend_from_slice(&[kind, 0]);
    h.extend_from_slice(&RUN.to_le_bytes());
    h.extend_from_slice(&[0; 4]);
    h.extend_from_slice(&[0; 4]);
    h.extend_from_slice(&seq.to_le_bytes());
    h
}

/// A valid transition batch of `n` rows with these values.
fn transitions(n: usize, values: &[f32], priority: bool) -> Vec<u8> {
    let v = |len: usize, k: usize| -> Vec<f32> {
        (0..len).map(|i| values[(i + k) % values.len()]).collect()
    };
    let (obs, action, reward, next_obs) = (v(3 * n, 0), v(n, 1), v(n, 2), v(3 * n, 3));
    let flags: Vec<u8> = (0..n).map(|i| (i % 2) as u8).collect();
    let p: Vec<f32> = v(n, 4).iter().map(|x| x.abs()).collect();
    let mut buf = Vec::new();
    TransitionBatch {
        actor: 1,
        stream: 2,
        seq: 3,
        rows: crate::Transitions {
            obs: &obs,
            action: &action,
            reward: &reward,
            next_obs: &next_obs,
            terminated: &flags,
            truncated: &flags,
        },
        priority: priority.then_some(&p[..]),
    }
    .encode(RUN, 3, 1, &mut buf)
    .expect("a consistent batch encodes");
    buf
}

fn corpus() -> Vec<(String, Vec<u8>)> {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("corpus/wire");
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .expect("proto/corpus/wire")
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "bin"))
        .collect();
    files.sort();
    files
        .into_iter()
        .map(|p| {
            (
                p.display().to_string(),
                std::fs::read(&p).expect("a corpus file"),
            )
        })
        .collect()
}

#[test]
fn every_message_of_the_corpus_is_refused_by_every_decoder() {
    let corpus = corpus();
    assert!(corpus.len() >= 10, "{} files", corpus.len());
    for (name, bytes) in corpus {
        assert_eq!(decode_all(&bytes), 0, "{name} was accepted");
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2000))]

    #[test]
    fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
        decode_all(&bytes);
    }

    #[test]
    fn a_valid_header_over_an_arbitrary_body_never_panics(
        kind in 0u8..16,
        body in proptest::collection::vec(any::<u8>(), 0..512),
    ) {
        let mut bytes = header(kind, 7);
        bytes.extend_from_slice(&body);
        prop_assert!(decode_all(&bytes) <= 1);
    }

    #[test]
    fn spoiled_batches_are_refused_or_still_valid(
        n in 1usize..8,
        values in proptest::collection::vec(-1e6f32..1e6, 1..16),
        priority in any::<bool>(),
        flips in proptest::collection::vec((any::<usize>(), any::<u8>()), 0..4),
        cut in any::<usize>(),
        grow in proptest::collection::vec(any::<u8>(), 0..8),
    ) {
        let good = transitions(n, &values, priority);
        prop_assert_eq!(decode_all(&good), 1);
        let mut bad = good.clone();
        for (at, x) in &flips {
            let i = at % bad.len();
            bad[i] ^= x;
        }
        prop_assert!(decode_all(&bad) <= 1);
        if let Ok(v) = TransitionBatch::view(&bad, &EXPECT) {
            // What decodes is what an encoder writes: finite floats, 0/1 flags.
            let b = v.batch();
            prop_assert!(b.rows.obs.iter().chain(b.rows.reward).all(|x| x.is_finite()));
            prop_assert!(b.rows.terminated.iter().all(|&x| x <= 1));
        }
        decode_all(&good[..cut % good.len()]);
        let mut longer = good;
        longer.extend_from_slice(&grow);
        prop_assert!(grow.is_empty() || TransitionBatch::view(&longer, &EXPECT).is_err());
    }

    #[test]
    fn the_corpus_spoiled_further_never_panics(
        pick in any::<usize>(),
        flips in proptest::collection::vec((any::<usize>(), any::<u8>()), 1..6),
    ) {
        let corpus = corpus();
        let mut bytes = corpus[pick % corpus.len()].1.clone();
        for (at, x) in flips {
            if !bytes.is_empty() {
                let i = at % bytes.len();
                bytes[i] ^= x;
            }
        }
        decode_all(&bytes);
    }
}

/// Writes the corpus: one malformed message per reason, each a valid one spoiled in one place.
#[test]
#[ignore = "writes proto/corpus/wire: cargo test -p apex-proto write_corpus -- --ignored"]
fn write_corpus() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("corpus/wire");
    std::fs::create_dir_all(&dir).unwrap();
    let good = transitions(4, &[0.5, -1.0, 2.0, 3.5, 0.25], true);
    let f32_at = |field: usize| HEADER_LEN + 16 + 4 * field;
    let mut cases: Vec<(&str, Vec<u8>)> = Vec::new();
    let spoil = |at: usize, with: &[u8]| {
        let mut b = good.clone();
        b[at..at + with.len()].copy_from_slice(with);
        b
    };
    cases.push(("empty", Vec::new()));
    cases.push(("header-only", header(1, 0)));
    cases.push(("bad-magic", spoil(0, b"APXX")));
    cases.push(("other-version", spoil(4, &99u16.to_le_bytes())));
    cases.push(("unknown-kind", spoil(6, &[200])));
    cases.push(("other-run", spoil(8, &7u64.to_le_bytes())));
    cases.push(("count-zero", spoil(HEADER_LEN, &0u32.to_le_bytes())));
    cases.push(("count-huge", spoil(HEADER_LEN, &u32::MAX.to_le_bytes())));
    cases.push(("obs-dim-wrong", spoil(HEADER_LEN + 4, &4u16.to_le_bytes())));
    cases.push(("flags-unknown", spoil(HEADER_LEN + 8, &2u32.to_le_bytes())));
    cases.push(("obs-nan", spoil(f32_at(0), &f32::NAN.to_le_bytes())));
    cases.push((
        "reward-infinite",
        spoil(f32_at(16), &f32::INFINITY.to_le_bytes()),
    ));
    cases.push((
        "priority-negative",
        spoil(f32_at(32), &(-1f32).to_le_bytes()),
    ));
    cases.push(("terminated-not-a-flag", spoil(good.len() - 8, &[7])));
    cases.push(("cut-short", good[..good.len() - 3].to_vec()));
    cases.push(("trailing-bytes", [good.clone(), vec![0; 5]].concat()));
    let mut hello = Vec::new();
    Hello {
        role: Role::Actor,
        id: 1,
        pid: 2,
        spec_hash: 3,
        net_hash: 4,
        stream: 5,
        spec_json: String::new(),
        host: "robot".into(),
    }
    .encode(RUN, &mut hello);
    let host_len = hello.len() - 5 - 4;
    let mut long = hello.clone();
    long[host_len..host_len + 4].copy_from_slice(&u32::MAX.to_le_bytes());
    cases.push(("hello-host-length-huge", long));
    let mut not_text = hello.clone();
    let last = not_text.len() - 1;
    not_text[last] = 0xff;
    cases.push(("hello-host-not-utf8", not_text));
    let mut ack = Vec::new();
    Ack {
        actor: 1,
        stream: 2,
        next: 3,
        resend: true,
        echo: 4,
        evaluates: false,
    }
    .encode(RUN, &mut ack);
    ack[HEADER_LEN + 4] = 4;
    cases.push(("ack-flags-unknown", ack));
    let mut status = Vec::new();
    ReplayStatus {
        incarnation: 1,
        inserted: 10,
        size: 10,
    }
    .encode(RUN, &mut status);
    let size_at = status.len() - 8;
    status[size_at..].copy_from_slice(&11u64.to_le_bytes());
    cases.push(("replay-status-holds-more-than-it-took", status));
    for (name, bytes) in cases {
        std::fs::write(dir.join(format!("{name}.bin")), bytes).unwrap();
    }
}
