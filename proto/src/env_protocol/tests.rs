use super::examples::{DIMS, spec, stepped, stepped_part};
use super::*;
use proptest::prelude::*;

fn bytes_of_stepped() -> Vec<u8> {
    let mut buf = Vec::new();
    stepped().encode(9, &DIMS, &mut buf).unwrap();
    buf
}

#[test]
fn every_message_round_trips() {
    let mut buf = Vec::new();
    encode_spec_request(1, &mut buf);
    assert_eq!(decode_spec_request(&buf), Ok(1));
    encode_spec(2, &spec(), &mut buf);
    assert_eq!(decode_spec(&buf), Ok((2, spec())));
    for seed in [None, Some(u64::MAX)] {
        Reset { seed }.encode(3, &mut buf);
        assert_eq!(Reset::decode(&buf), Ok((3, Reset { seed })));
    }
    for (first, actions) in [(0, vec![0.5, -2.0]), (1, vec![-2.0])] {
        Step::encode(4, first, &actions, &DIMS, &mut buf).unwrap();
        let step = Step { first, actions };
        assert_eq!(Step::decode(&buf, &DIMS), Ok((4, step)));
    }
    let obs = Observations {
        obs: vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
    };
    obs.encode(5, &DIMS, &mut buf).unwrap();
    assert_eq!(Observations::decode(&buf, &DIMS), Ok((5, obs)));
    assert_eq!(
        Stepped::decode(&bytes_of_stepped(), &DIMS),
        Ok((9, stepped()))
    );
    encode_failure(6, "reset raised: RuntimeError", &mut buf);
    assert_eq!(
        decode_failure(&buf),
        Ok((6, "reset raised: RuntimeError".to_string()))
    );
    assert_eq!(peek(&buf), Ok((Kind::Failure, 6)));
}

#[test]
fn a_sender_cannot_emit_what_a_receiver_would_refuse() {
    let mut buf = Vec::new();
    assert!(Step::encode(1, 0, &[], &DIMS, &mut buf).is_err());
    assert!(Step::encode(1, 1, &[0.5, 0.5], &DIMS, &mut buf).is_err());
    assert!(Step::encode(1, 2, &[0.5], &DIMS, &mut buf).is_err());
    let mut short = stepped();
    short.terminated.pop();
    let err = short.encode(1, &DIMS, &mut buf).unwrap_err();
    assert!(err.to_string().contains("terminated"), "{err}");
}

#[test]
fn answers_that_break_the_contract_are_refused_naming_the_field() {
    let refused = |s: Stepped| {
        let mut buf = Vec::new();
        s.encode(1, &DIMS, &mut buf).unwrap();
        Stepped::decode(&buf, &DIMS).unwrap_err().to_string()
    };
    let mut nan = stepped();
    nan.next_obs[4] = f32::NAN;
    assert!(refused(nan).contains("next_obs"));
    let mut ended = stepped();
    ended.terminated[0] = 1;
    assert!(refused(ended).contains("status"));
    let mut unexplained = stepped();
    unexplained.failures.clear();
    assert!(refused(unexplained).contains("failures"));
    let mut stopped = stepped();
    stopped.truncated[1] = 0;
    assert!(refused(stopped).contains("status"));
    // Another server's sizes, another protocol, another kind.
    let other = Dims { obs: 4, ..DIMS };
    let err = Stepped::decode(&bytes_of_stepped(), &other).unwrap_err();
    assert!(err.to_string().contains("obs_dim"), "{err}");
    let mut old = bytes_of_stepped();
    old[4] = 9;
    assert_eq!(
        Stepped::decode(&old, &DIMS),
        Err(WireError::Version {
            got: 9,
            speaks: VERSION
        })
    );
    // A part of the envs: the failure names its env among all of them.
    let part = |env: u32| {
        let mut s = stepped_part();
        s.failures[0].env = env;
        s
    };
    let mut buf = Vec::new();
    part(1).encode(2, &DIMS, &mut buf).unwrap();
    assert_eq!(Stepped::decode(&buf, &DIMS), Ok((2, part(1))));
    assert!(refused(part(0)).contains("failure env"));
    let beyond = Stepped {
        first: 2,
        ..part(2)
    };
    assert!(beyond.encode(2, &DIMS, &mut buf).is_err());
    let err = Observations::decode(&bytes_of_stepped(), &DIMS).unwrap_err();
    assert!(err.to_string().contains("Observations"), "{err}");
}

#[test]
fn a_spec_no_env_could_have_is_refused_naming_the_field() {
    let refused = |f: fn(&mut ServedSpec)| {
        let mut s = spec();
        f(&mut s);
        ServedSpec::from_json(&s.to_json()).unwrap_err().field
    };
    assert_eq!(refused(|s| s.num_envs = 0), "num_envs");
    assert_eq!(refused(|s| s.protocol = 1), "protocol");
    assert_eq!(
        refused(|s| s.aux_target_dims = Some(vec![3])),
        "aux_target_dims"
    );
    assert_eq!(
        refused(|s| s.action_space.high[0] = -3.0),
        "action_space[0]"
    );
    assert_eq!(refused(|s| s.max_episode_steps = 0), "max_episode_steps");
    let err = ServedSpec::from_json("{\"protocol\": 1}").unwrap_err();
    assert_eq!(err.field, "spec", "{err}");
    // The run's spec is the served one under the run's id.
    let run = spec().run_spec("ext:pendulum");
    assert_eq!(
        (run.env_id.as_str(), run.obs_dim(), run.act_dim()),
        ("ext:pendulum", 3, 1)
    );
}

/// Every decoder on `bytes`: none may panic.
fn decode_all(bytes: &[u8]) {
    let _ = peek(bytes);
    let _ = decode_spec_request(bytes);
    let _ = decode_spec(bytes);
    let _ = decode_failure(bytes);
    let _ = Reset::decode(bytes);
    let _ = Step::decode(bytes, &DIMS);
    let _ = Observations::decode(bytes, &DIMS);
    let _ = Stepped::decode(bytes, &DIMS);
}

proptest! {
    #[test]
    fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..400)) {
        decode_all(&bytes);
    }

    /// A byte changed, the message cut short or grown: refused, or still a valid answer.
    #[test]
    fn spoiled_answers_are_refused_or_still_valid(at in any::<usize>(), byte in any::<u8>(), how in 0..3u8) {
        let mut b = bytes_of_stepped();
        let i = at % b.len();
        match how {
            0 => b[i] = byte,
            1 => b.truncate(i),
            _ => b.insert(i, byte),
        }
        decode_all(&b);
        if let Ok((_, s)) = Stepped::decode(&b, &DIMS) {
            prop_assert!(s.obs.iter().chain(&s.next_obs).all(|x| x.is_finite()));
            prop_assert_eq!(s.failures.len(), s.status.iter().filter(|&&x| x == Status::Failed).count());
        }
    }
}
