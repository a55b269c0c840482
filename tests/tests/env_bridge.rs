//! Your own env: gymnasium envs served from Python by `apexrl.serve` (the repository's
//! `python/` package) to apex actors over the env protocol, on this host's iceoryx2.

use apex_envs::{BatchEnv, VecStep};
use apex_proto::env_protocol::{self as ep, Observations, Reset, Step, Stepped, examples};
use apex_tests::{Child, apex, python_with_apexrl, read_json, test_run_id, text, wait_for};
use std::io::Write;
use std::ops::Range;
use std::path::Path;
use std::process::Stdio;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

const TARGET: f64 = -250.0;

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

fn unhex(s: &str) -> Vec<u8> {
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap())
        .collect()
}

/// What `tests/python/SCRIPT`, given `input` as JSON on its stdin, prints as JSON.
fn python_json(script: &str, input: &serde_json::Value) -> serde_json::Value {
    let script = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("python")
        .join(script);
    let mut child = python_with_apexrl()
        .arg(script)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("the tests' python (scripts/setup-mujoco --venv)");
    let mut stdin = child.stdin.take().unwrap();
    stdin.write_all(input.to_string().as_bytes()).unwrap();
    drop(stdin);
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "{}", text(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn the_python_codec_writes_and_reads_every_message_as_the_rust_one_does() {
    let (dims, spec) = (examples::DIMS, examples::spec());
    let (stepped, part) = (examples::stepped(), examples::stepped_part());
    let (actions, obs) = (vec![0.5, -2.0], vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
    let mut b = Vec::new();
    let mut messages = serde_json::Map::new();
    let mut add = |name: &str, bytes: &[u8], values: serde_json::Value| {
        messages.insert(
            name.into(),
            serde_json::json!({"hex": hex(bytes), "values": values}),
        );
    };
    ep::encode_spec_request(1, &mut b);
    add("spec_request", &b, serde_json::json!({"seq": 1}));
    ep::encode_spec(2, &spec, &mut b);
    let spec_json: serde_json::Value = serde_json::from_str(&spec.to_json()).unwrap();
    add("spec", &b, serde_json::json!({"seq": 2, "spec": spec_json}));
    Reset { seed: None }.encode(3, &mut b);
    add(
        "reset_unseeded",
        &b,
        serde_json::json!({"seq": 3, "seed": null}),
    );
    Reset {
        seed: Some(u64::MAX),
    }
    .encode(4, &mut b);
    add(
        "reset_seeded",
        &b,
        serde_json::json!({"seq": 4, "seed": u64::MAX}),
    );
    Step::encode(5, 0, &actions, &dims, &mut b).unwrap();
    add(
        "step",
        &b,
        serde_json::json!({"seq": 5, "first": 0, "actions": actions}),
    );
    Step::encode(5, 1, &actions[1..], &dims, &mut b).unwrap();
    add(
        "step_part",
        &b,
        serde_json::json!({"seq": 5, "first": 1, "actions": &actions[1..]}),
    );
    Observations { obs: obs.clone() }
        .encode(6, &dims, &mut b)
        .unwrap();
    add(
        "observations",
        &b,
        serde_json::json!({"seq": 6, "obs": obs}),
    );
    for (name, s) in [("stepped", &stepped), ("stepped_part", &part)] {
        s.encode(7, &dims, &mut b).unwrap();
        let status: Vec<u8> = s.status.iter().map(|&s| s as u8).collect();
        let failures: Vec<_> = s
            .failures
            .iter()
            .map(|f| serde_json::json!([f.env, f.step, f.message]))
            .collect();
        add(
            name,
            &b,
            serde_json::json!({
                "seq": 7, "first": s.first, "obs": s.obs, "next_obs": s.next_obs, "reward": s.reward,
                "terms": s.terms, "terminated": s.terminated, "truncated": s.truncated,
                "status": status, "failures": failures,
            }),
        );
    }
    ep::encode_failure(8, "reset raised: RuntimeError: no block", &mut b);
    add(
        "failure",
        &b,
        serde_json::json!({"seq": 8, "message": "reset raised: RuntimeError: no block"}),
    );
    let cases = serde_json::json!({
        "dims": {"envs": 2, "obs": 3, "act": 1, "terms": 1},
        "messages": messages,
    });
    let got = python_json("protocol_drift.py", &cases);
    assert_eq!(got["problems"], serde_json::json!([]), "{got}");
    // And what apexrl wrote, apex reads back to the same values.
    let of = |name: &str| unhex(got["encoded"][name].as_str().unwrap());
    assert_eq!(ep::decode_spec(&of("spec")), Ok((2, spec)));
    assert_eq!(
        Stepped::decode(&of("stepped"), &dims),
        Ok((7, stepped.clone()))
    );
    assert_eq!(Stepped::decode(&of("stepped_part"), &dims), Ok((7, part)));
    assert_eq!(
        Step::decode(&of("step_part"), &dims).unwrap().1,
        Step {
            first: 1,
            actions: actions[1..].to_vec()
        }
    );
    assert_eq!(
        Reset::decode(&of("reset_seeded")),
        Ok((
            4,
            Reset {
                seed: Some(u64::MAX)
            }
        ))
    );
    assert_eq!(Step::decode(&of("step"), &dims).unwrap().1.actions, actions);
    assert_eq!(
        Observations::decode(&of("observations"), &dims)
            .unwrap()
            .1
            .obs,
        obs
    );
}

/// An env server of a test, stopped with SIGTERM when dropped (it then removes its
/// shared-memory files), killed if it does not stop.
struct Server(Child);

impl Drop for Server {
    fn drop(&mut self) {
        self.0.terminate(Duration::from_secs(10));
    }
}

/// `tests/python/serve_gym.py NAME ENV N ARGS`, up once its server is listed on this host.
fn serve(name: &str, env: &str, n: usize, args: &[&str], log: &Path) -> Server {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("python/serve_gym.py");
    let server = Child::spawn(
        python_with_apexrl()
            .arg(script)
            .args([name, env, &n.to_string()])
            .args(args)
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(log).unwrap()),
    );
    wait_for("the env server", Duration::from_secs(60), || {
        let up = apex_transport::env_port::env_servers(name).ok()?;
        (!up.is_empty()).then_some(())
    });
    Server(server)
}

#[test]
fn gymnasium_pendulum_served_from_python_trains_a_distributed_run() {
    let dir = tempfile::tempdir().unwrap();
    let name = test_run_id("pendulum");
    let id = format!("ext:{name}");
    // The learner's host builds no such env: it only knows it from the server's spec.
    assert!(apex_envs::make(&id).is_err());
    let _server = serve(&name, "Pendulum-v1", 4, &[], &dir.path().join("server.log"));
    let run = dir.path().join("run");
    let out = apex(
        &[
            "train",
            "--env",
            &id,
            "--steps",
            "15000",
            "--quiet",
            "--run-dir",
            run.to_str().unwrap(),
        ],
        Duration::from_secs(600),
    );
    assert!(out.status.success(), "{}", text(&out.stderr));
    let summary = read_json(&run, "summary.json");
    assert_eq!(summary["evaluated_on"], "actor", "{summary}");
    let best = summary["best_eval_return"].as_f64().expect("an evaluation");
    assert!(
        best >= TARGET,
        "best eval return {best} < {TARGET}: {summary}"
    );
    let spec = read_json(&run, "spec.json");
    assert_eq!(spec["env_id"], id.as_str());
    // The last evaluation came too: the learner did not wait for it in vain.
    let learner = std::fs::read_to_string(run.join("logs/learner.log")).unwrap_or_default();
    assert!(!learner.contains("no actor reported"), "{learner}");
    // One actor for the one server, which took its four envs, and none of them failed.
    let actor = read_json(&run, "actor-0.json");
    assert_eq!(actor["envs"], 4, "{actor}");
    assert!(
        actor["transitions_collected"].as_u64() >= Some(15000),
        "{actor}"
    );
    assert_eq!(actor["env_failures"], 0, "{actor}");
    assert!(!run.join("actor-1.json").exists());
}

#[test]
fn a_served_env_that_raises_or_returns_nan_is_counted_and_its_episode_ends() {
    let dir = tempfile::tempdir().unwrap();
    let name = test_run_id("faults");
    let args = ["--fail", "--max-episode-steps", "100"];
    let _server = serve(
        &name,
        "Pendulum-v1",
        3,
        &args,
        &dir.path().join("server.log"),
    );
    let stop = Arc::new(AtomicBool::new(false));
    let m = apex_telemetry::Metrics::new();
    let mut envs = apex_actor::ext_env::ExtEnv::connect(&name, 1, stop, &m).unwrap();
    assert_eq!(envs.len(), 3);
    let (mut failed, mut finished, mut rows) = (vec![0; 3], vec![0; 3], 0);
    for _ in 0..300 {
        let step = envs.step(&[0.5, -0.5, 0.0]).unwrap();
        for &i in &step.failed {
            failed[i] += 1;
        }
        for &(i, _, len) in &step.finished {
            finished[i] += 1;
            assert_eq!(len, 100, "env {i} ran to its time limit");
        }
        rows += 3 - step.failed.len();
    }
    // Env 0 fails at its 37th step, env 1 at its 50th: episodes of 37 and 50 steps, cut short
    // and never counted as finished; env 2 runs its three episodes of 100 steps.
    assert_eq!(failed, vec![300 / 37, 300 / 50, 0]);
    assert_eq!(finished, vec![0, 0, 3]);
    assert_eq!(rows, 900 - 300 / 37 - 300 / 50);
    let page = m.render();
    let failures = apex_telemetry::scrape_value(&page, "apex_actor_env_failures_total");
    assert_eq!(failures, Some((300 / 37 + 300 / 50) as f64), "{page}");
}

#[test]
fn half_cheetah_through_the_bridge_is_gymnasiums_own_bit_for_bit_across_resets() {
    bridged_half_cheetah_is_gymnasiums_own(1, false);
}

#[test]
fn half_cheetahs_stepped_in_halves_are_gymnasiums_own_bit_for_bit_across_resets() {
    bridged_half_cheetah_is_gymnasiums_own(3, false);
}

#[test]
fn a_gymnasium_vector_env_through_the_bridge_is_gymnasiums_own_bit_for_bit_across_resets() {
    bridged_half_cheetah_is_gymnasiums_own(2, true);
}

/// `n` HalfCheetah envs served (`vector`: as one `gymnasium.vector.SyncVectorEnv` that resets
/// in the same step), stepped through the bridge with one action sequence for all (in halves
/// where the server steps a part of its envs, one half's step under way while the other's
/// begins, as an actor steps them): env `i` sees exactly what gymnasium's own env seeded
/// `seed + i` sees, across two truncations.
fn bridged_half_cheetah_is_gymnasiums_own(n: usize, vector: bool) {
    let dir = tempfile::tempdir().unwrap();
    let name = test_run_id("cheetah");
    let (steps, limit, seed) = (70, 30, 7u64);
    let mut args = vec!["--max-episode-steps", "30"];
    if vector {
        args.push("--vector");
    }
    let _server = serve(
        &name,
        "HalfCheetah-v5",
        n,
        &args,
        &dir.path().join("server.log"),
    );
    let stop = Arc::new(AtomicBool::new(false));
    let m = apex_telemetry::Metrics::new();
    let mut envs = apex_actor::ext_env::ExtEnv::connect(&name, seed, stop, &m).unwrap();
    assert_eq!(envs.len(), n);
    let actions: Vec<Vec<f32>> = (0..steps)
        .map(|t| {
            (0..6)
                .map(|j| ((t * 7 + j * 3) as f32 * 0.37).sin())
                .collect()
        })
        .collect();
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<u32>>();
    let row = |v: &[f32], i: usize| bits(&v[i * 17..(i + 1) * 17]);
    let mut seen: Vec<Vec<serde_json::Value>> = (0..n)
        .map(|i| vec![serde_json::json!(row(envs.obs(), i))])
        .collect();
    let mut record = |s: &VecStep, obs: &[f32], rows: Range<usize>| {
        for i in rows {
            seen[i].push(serde_json::json!({
                "next_obs": row(&s.next_obs, i), "reward": s.reward[i].to_bits(),
                "terminated": s.terminated[i] == 1, "truncated": s.truncated[i] == 1,
                "obs": row(obs, i),
            }));
        }
    };
    assert_eq!(envs.halves().is_some(), n >= 2 && !vector);
    match envs.halves() {
        None => {
            for a in &actions {
                let s = envs.step(&a.repeat(n)).unwrap().clone();
                record(&s, envs.obs(), 0..n);
            }
        }
        Some(h) => {
            let halves = [h.half(0), h.half(1)];
            let of = |t: usize, half: usize| actions[t].repeat(halves[half].len());
            h.begin(0, &of(0, 0)).unwrap();
            for t in 0..steps {
                h.begin(1, &of(t, 1)).unwrap();
                let s = h.end(0).unwrap().clone();
                record(&s, h.obs(), halves[0].clone());
                if t + 1 < steps {
                    h.begin(0, &of(t + 1, 0)).unwrap();
                }
                let s = h.end(1).unwrap().clone();
                record(&s, h.obs(), halves[1].clone());
            }
        }
    }
    for (i, seen) in seen.iter().enumerate() {
        let ask = serde_json::json!({
            "env_id": "HalfCheetah-v5", "max_episode_steps": limit, "seed": seed + i as u64,
            "actions": actions,
        });
        let reference = python_json("reference_steps.py", &ask);
        assert_eq!(seen[0], reference["first"], "env {i}'s first observation");
        let truncations = (1..=steps)
            .filter(|t| reference["steps"][t - 1]["truncated"] == true)
            .count();
        assert_eq!(
            truncations,
            steps / limit,
            "two truncations, each with its auto-reset"
        );
        for t in 1..=steps {
            assert_eq!(seen[t], reference["steps"][t - 1], "env {i}, step {t}");
        }
    }
}

#[test]
fn an_env_server_killed_mid_run_is_waited_for_and_the_run_goes_on_with_its_successor() {
    let dir = tempfile::tempdir().unwrap();
    let name = test_run_id("killed");
    let server_log = dir.path().join("server.log");
    let mut first = serve(&name, "Pendulum-v1", 2, &[], &server_log);
    let run = dir.path().join("run");
    let mut launcher = Child::spawn(
        std::process::Command::new(apex_tests::apex_bin())
            .args(["train", "--env", &format!("ext:{name}"), "--steps", "8000"])
            .args(["--quiet", "--run-dir"])
            .arg(&run)
            .env("RUST_LOG", "warn,apex_actor=info")
            .stdout(Stdio::null())
            .stderr(Stdio::null()),
    );
    let actor_log = || std::fs::read_to_string(run.join("logs/actor-0.log")).unwrap_or_default();
    let value = |role: &str, series: &str| {
        let page = apex_telemetry::fetch(apex_process::endpoint(&run, role)?, "/metrics").ok()?;
        apex_telemetry::scrape_value(&page, series)
    };
    let stepped = || value("actor-0", "apex_actor_env_steps_total");
    wait_for(
        "transitions from the first server",
        Duration::from_secs(120),
        || (value("replay", "apex_replay_transitions_received_total")? >= 2000.0).then_some(()),
    );
    apex_tests::signal(first.0.0.id(), "-9");
    let _ = first.0.0.wait();
    wait_for("the actor to notice", Duration::from_secs(30), || {
        actor_log().contains("the env server is gone").then_some(())
    });
    // It waits, stepping nothing (what it collected still goes out), until a server of the
    // name is back: once it says it waits, its steps stay where they were.
    let before = stepped();
    wait_for(
        "the actor to wait for a server",
        Duration::from_secs(30),
        || {
            actor_log()
                .contains("waiting for a free env server")
                .then_some(())
        },
    );
    assert_eq!(stepped(), before, "env steps without a server");
    let _second = serve(&name, "Pendulum-v1", 2, &[], &server_log);
    let status = wait_for("the run to end", Duration::from_secs(300), || {
        launcher.0.try_wait().ok().flatten()
    });
    assert!(status.success(), "{}", actor_log());
    let summary = read_json(&run, "summary.json");
    assert_eq!(summary["restarts"]["actors"], 0, "{summary}");
    assert_eq!(summary["ended"], "steps", "{summary}");
    let actor = read_json(&run, "actor-0.json");
    assert_eq!(actor["servers_lost"], 1, "{actor}");
    assert!(
        actor_log().contains("env server claimed again"),
        "{}",
        actor_log()
    );
    // Nothing the actor collected went missing: the replay holds it, or it was never
    // acknowledged at the end.
    let stats = read_json(&run, "replay-stats.json");
    let (got, collected) = (
        stats["transitions_received"].as_u64().unwrap(),
        actor["transitions_collected"].as_u64().unwrap(),
    );
    let held = actor["unacknowledged"].as_u64().unwrap();
    assert!(
        got <= collected && got + held >= collected,
        "{stats} {actor}"
    );
}

/// User and system CPU seconds process `pid` has used (`/proc/<pid>/stat`, in clock ticks of
/// 10 ms).
fn cpu_s(pid: u32) -> Option<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let after = stat.rsplit_once(')')?.1;
    let f: Vec<&str> = after.split_whitespace().collect();
    let ticks: u64 = f.get(11)?.parse::<u64>().ok()? + f.get(12)?.parse::<u64>().ok()?;
    Some(ticks as f64 / 100.0)
}

#[test]
fn an_actor_waits_for_a_robots_slow_steps_and_long_reset_without_spinning() {
    let dir = tempfile::tempdir().unwrap();
    let name = test_run_id("slow");
    let args = ["--slow", "--max-episode-steps", "10"];
    let _server = serve(
        &name,
        "Pendulum-v1",
        1,
        &args,
        &dir.path().join("server.log"),
    );
    let (run, cfg) = (dir.path().join("run"), dir.path().join("slow.toml"));
    std::fs::write(
        &cfg,
        "ofenet_pretrain_steps = 10\neval_every = 1000000\neval_episodes = 1\n\
         [actors]\nflush_rows = 5\n[rate_limiter]\nmin_size = 20\ntolerance = 2560.0\n",
    )
    .unwrap();
    let mut launcher = Child::spawn(
        std::process::Command::new(apex_tests::apex_bin())
            .args(["train", "--env", &format!("ext:{name}"), "--steps", "60"])
            .args(["--quiet", "--config"])
            .arg(&cfg)
            .arg("--run-dir")
            .arg(&run)
            .env("RUST_LOG", "warn,apex_actor=info")
            .stdout(Stdio::null())
            .stderr(Stdio::null()),
    );
    let waited = || {
        let actor = apex_process::endpoint(&run, "actor-0")?;
        let page = apex_telemetry::fetch(actor, "/metrics").ok()?;
        apex_telemetry::scrape_value(&page, "apex_actor_env_wait_seconds")
    };
    // The second episode's reset: the step that ends the first waits 20 s for its answer.
    wait_for("the long reset", Duration::from_secs(60), || {
        (waited()? >= 1.0).then_some(())
    });
    let run_s = run.to_str().unwrap();
    let actor = apex_tests::pid_of(run_s, "apex-actor").expect("the actor");
    let (t0, c0) = (std::time::Instant::now(), cpu_s(actor).unwrap());
    // Its CPU over 11 s or more of the same wait, as its own gauge counts the wait.
    let from = waited().unwrap();
    wait_for("11 s more of the reset", Duration::from_secs(60), || {
        (waited()? >= from + 11.0).then_some(())
    });
    let (wall, cpu) = (t0.elapsed().as_secs_f64(), cpu_s(actor).unwrap() - c0);
    assert!(waited().unwrap() >= 12.0, "still waiting");
    eprintln!("the actor used {cpu:.2} s of CPU in {wall:.1} s of waiting");
    assert!(cpu < 0.05 * wall, "{cpu} s of CPU in {wall} s");
    let status = wait_for("the run to end", Duration::from_secs(120), || {
        launcher.0.try_wait().ok().flatten()
    });
    let log = std::fs::read_to_string(run.join("logs/actor-0.log")).unwrap_or_default();
    assert!(status.success(), "{log}");
    assert!(
        log.contains("waiting for the env server to answer its step"),
        "{log}"
    );
    // A waiting actor is not a lost one: it kept saying so to the replay.
    let replay = std::fs::read_to_string(run.join("logs/replay.log")).unwrap_or_default();
    assert!(!replay.contains("link is down"), "{replay}");
    let summary = read_json(&run, "summary.json");
    assert_eq!(summary["ended"], "steps", "{summary}");
}

#[test]
fn the_first_remote_actor_brings_the_spec_and_its_ofenet_dims_and_one_of_another_env_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let (name, id) = (test_run_id("two-envs"), test_run_id("two-envs-run"));
    let env = format!("ext:{name}");
    let endpoint = format!("tcp/127.0.0.1:{}", apex_tests::free_port());
    let aux = ["--aux-target-dims", "0,2"];
    let _pendulum = serve(&name, "Pendulum-v1", 1, &aux, &dir.path().join("a.log"));
    // A run with no env of its own, all of its actors remote: the first brings Pendulum.
    let run = dir.path().join("run");
    let _launcher = Child::spawn(
        std::process::Command::new(apex_tests::apex_bin())
            .args(["train", "--env", &env, "--actors", "0", "--quiet"])
            .args(["--listen", &endpoint, "--run-id", &id, "--run-dir"])
            .arg(&run)
            .env("RUST_LOG", "warn")
            .stdout(Stdio::null())
            .stderr(Stdio::null()),
    );
    let actor = |n: u32, log: &str| {
        Child::spawn(
            std::process::Command::new(apex_tests::bin("apex-actor"))
                .args(["--connect", &endpoint, "--run-id", &id, "--env", &env])
                .args(["--actor-id", &n.to_string(), "--run-dir"])
                .arg(dir.path().join(format!("actor-{n}")))
                .env("RUST_LOG", "warn")
                .stdout(Stdio::null())
                .stderr(std::fs::File::create(dir.path().join(log)).unwrap()),
        )
    };
    let _first = actor(100, "first.log");
    wait_for(
        "the run's spec, from its first actor",
        Duration::from_secs(60),
        || run.join("spec.json").exists().then_some(()),
    );
    let spec = read_json(&run, "spec.json");
    assert_eq!(
        spec["observation_space"]["low"].as_array().map(Vec::len),
        Some(3)
    );
    // The dims the server names for OFENet reach the learner, whose host has no env.
    assert_eq!(spec["aux_target_dims"], serde_json::json!([0, 2]), "{spec}");
    let target_dims = || {
        let text = std::fs::read_to_string(run.join("config.toml")).ok()?;
        let cfg = apex_run::TrainConfig::from_toml(&text, "config.toml").ok()?;
        let dims = cfg.learner.ofenet.target_dims;
        (!dims.is_empty()).then_some(dims)
    };
    let dims = wait_for(
        "the learner's OFENet targets",
        Duration::from_secs(30),
        target_dims,
    );
    assert_eq!(dims, [0, 2]);
    // A second server of the name serves MountainCarContinuous: its actor brings another env.
    let _other = serve(
        &name,
        "MountainCarContinuous-v0",
        1,
        &[],
        &dir.path().join("b.log"),
    );
    let mut second = actor(101, "second.log");
    let status = wait_for("the second actor to exit", Duration::from_secs(60), || {
        second.0.try_wait().ok().flatten()
    });
    let err = std::fs::read_to_string(dir.path().join("second.log")).unwrap();
    assert_eq!(status.code(), Some(78), "{err}");
    assert!(
        err.contains("this actor's env is") && err.contains("the run's is"),
        "{err}"
    );
    // Both specs, whole: the second's 2-dim observation and the run's 3-dim one.
    let (this, run_s) = err.split_once("the run's is").unwrap();
    assert!(this.contains(&env) && run_s.contains(&env), "{err}");
}

#[test]
fn ctrl_c_while_a_run_waits_for_its_env_server_exits_130_and_starts_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let (run, log) = (dir.path().join("run"), dir.path().join("apex.log"));
    let env = format!("ext:{}", test_run_id("nobody"));
    let mut apex = Child::spawn(
        std::process::Command::new(apex_tests::apex_bin())
            .args([
                "train",
                "--env",
                &env,
                "--steps",
                "100",
                "--quiet",
                "--run-dir",
            ])
            .arg(&run)
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&log).unwrap()),
    );
    wait_for("its wait for a server", Duration::from_secs(30), || {
        let said = std::fs::read_to_string(&log).ok()?;
        said.contains("waiting for a free env server").then_some(())
    });
    apex_tests::signal(apex.0.id(), "-INT");
    let status = wait_for("apex to exit", Duration::from_secs(10), || {
        apex.0.try_wait().ok().flatten()
    });
    let said = std::fs::read_to_string(&log).unwrap();
    assert_eq!(status.code(), Some(130), "{said}");
    assert!(
        said.contains("no run was started") && !said.contains("Error"),
        "{said}"
    );
    assert!(!run.exists(), "{said}");
}
