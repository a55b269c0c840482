//! A stop (SIGTERM, as `timeout`, systemd or a cluster's scheduler send it) takes effect within
//! two seconds in every phase of a run, in both modes, and leaves a checkpoint that loads.

use apex_telemetry::{fetch, scrape_value};
use apex_tests::{Child, apex, apex_bin, pids_with_args, read_json, text, wait_for};
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

const PROMPT: Duration = Duration::from_secs(2);
const LIMIT: Duration = Duration::from_secs(120);

/// Where a run is when it is stopped.
#[derive(Clone, Copy, Debug)]
enum Phase {
    /// Uniform random actions before the first policy.
    RandomSteps,
    /// OFENet's pre-training updates.
    Pretraining,
    /// SAC updates.
    Updates,
}

/// A config that holds the run in `phase` long past the moment it is stopped.
fn holding(phase: Phase, distributed: bool) -> &'static str {
    match (phase, distributed) {
        (Phase::RandomSteps, false) => "random_steps = 100000000\n",
        (Phase::RandomSteps, true) => "[rate_limiter]\nmin_size = 100000000\n",
        (Phase::Pretraining, _) => "ofenet_pretrain_steps = 100000000\n",
        (Phase::Updates, _) => "eval_every = 500\n",
    }
}

/// Waits until the run in `run` is in `phase`: updates are seen in the learner's metrics (or, in
/// one process, in its first evaluation record); the warm-up phases last for as long as the
/// config holds them, so a few seconds in, the run is in them.
fn reach(phase: Phase, run: &Path, distributed: bool) {
    match phase {
        Phase::RandomSteps | Phase::Pretraining => {
            if distributed {
                wait_for("the learner's metrics", LIMIT, || {
                    apex_process::endpoint(run, "learner")
                });
            }
            std::thread::sleep(Duration::from_secs(3));
        }
        Phase::Updates if distributed => {
            wait_for("updates", LIMIT, || {
                let learner = apex_process::endpoint(run, "learner")?;
                let page = fetch(learner, "/metrics").ok()?;
                (scrape_value(&page, "apex_learner_grad_steps_total")? >= 10.0).then_some(())
            });
        }
        Phase::Updates => {
            wait_for("updates", LIMIT, || {
                let records = apex_learner::metrics::read(&run.join("metrics.jsonl")).ok()?;
                records.iter().any(|r| r.grad_steps >= 10).then_some(())
            });
        }
    }
}

fn stopped_promptly(phase: Phase, distributed: bool) {
    let dir = tempfile::tempdir().unwrap();
    let (run, cfg) = (dir.path().join("run"), dir.path().join("run.toml"));
    std::fs::write(&cfg, holding(phase, distributed)).unwrap();
    let mode: &[&str] = match distributed {
        true => &["--actors", "2"],
        false => &["--no-apex"],
    };
    let mut launched = Child::spawn(
        Command::new(apex_bin())
            .args(["train", "--quiet", "--steps", "1000000000"])
            .args(mode)
            .arg("--config")
            .arg(&cfg)
            .arg("--run-dir")
            .arg(&run)
            .env("RUST_LOG", "warn")
            .stdout(std::process::Stdio::null()),
    );
    reach(phase, &run, distributed);
    let sent = Instant::now();
    let term = Command::new("kill")
        .args(["-TERM", &launched.0.id().to_string()])
        .status()
        .unwrap();
    assert!(term.success());
    let status = wait_for("the run to stop", LIMIT, || {
        launched.0.try_wait().ok().flatten()
    });
    let took = sent.elapsed();
    let what = format!("{phase:?}, distributed {distributed}");
    assert!(status.success(), "{what}: {status:?}");
    eprintln!("{what}: stopped in {took:?}");
    assert!(took <= PROMPT, "{what}: stopped after {took:?}");
    assert_eq!(
        read_json(&run, "summary.json")["ended"],
        "stopped",
        "{what}"
    );
    let run_s = run.to_str().unwrap();
    let left = pids_with_args(&["--run-dir", run_s]);
    assert!(left.is_empty(), "{what}: processes left behind: {left:?}");
    let out = apex(
        &["eval", "--run-dir", run_s, "--episodes", "1"],
        Duration::from_secs(60),
    );
    assert!(out.status.success(), "{what}: {}", text(&out.stderr));
}

#[test]
fn sigterm_stops_a_single_process_run_promptly_in_every_phase() {
    for phase in [Phase::RandomSteps, Phase::Pretraining, Phase::Updates] {
        stopped_promptly(phase, false);
    }
}

#[test]
fn sigterm_stops_a_distributed_run_promptly_in_every_phase() {
    for phase in [Phase::RandomSteps, Phase::Pretraining, Phase::Updates] {
        stopped_promptly(phase, true);
    }
}
