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

/// Waits until the run in `run` is in `phase`, as the run shows it: distributed, in the
/// replay's and the learner's metrics; in one process, in its log (`log`) for the warm-up
/// phases and its first evaluation record for updates. The config holds the run in `phase`.
fn reach(phase: Phase, run: &Path, log: &Path, distributed: bool) {
    let scrape = |role: &str, series: &str| {
        let page = fetch(apex_process::endpoint(run, role)?, "/metrics").ok()?;
        scrape_value(&page, series)
    };
    let said = |line: &str| std::fs::read_to_string(log).is_ok_and(|l| l.contains(line));
    match (phase, distributed) {
        (Phase::RandomSteps, true) => wait_for("the actors' random steps", LIMIT, || {
            (scrape("replay", "apex_replay_transitions_received_total")? > 0.0).then_some(())
        }),
        (Phase::RandomSteps, false) => wait_for("the random steps", LIMIT, || {
            said("acting at random until the warm-up is collected").then_some(())
        }),
        (Phase::Pretraining, true) => wait_for("OFENet's pre-training", LIMIT, || {
            let pretraining = scrape("replay", "apex_replay_sampled_batches_total")? >= 1.0
                && scrape("learner", "apex_learner_grad_steps_total")? == 0.0;
            pretraining.then_some(())
        }),
        (Phase::Pretraining, false) => wait_for("OFENet's pre-training", LIMIT, || {
            said("pre-training OFENet on the warm-up data").then_some(())
        }),
        (Phase::Updates, true) => wait_for("updates", LIMIT, || {
            (scrape("learner", "apex_learner_grad_steps_total")? >= 10.0).then_some(())
        }),
        (Phase::Updates, false) => wait_for("updates", LIMIT, || {
            let records = apex_learner::metrics::read(&run.join("metrics.jsonl")).ok()?;
            records.iter().any(|r| r.grad_steps >= 10).then_some(())
        }),
    }
}

fn stopped_promptly(phase: Phase, distributed: bool) {
    let dir = tempfile::tempdir().unwrap();
    let (run, cfg) = (dir.path().join("run"), dir.path().join("run.toml"));
    let log = dir.path().join("stderr");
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
            .env("RUST_LOG", "warn,apex_run=info,apex_learner=info")
            .stdout(std::process::Stdio::null())
            .stderr(std::fs::File::create(&log).unwrap()),
    );
    reach(phase, &run, &log, distributed);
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
    let said = || std::fs::read_to_string(&log).unwrap_or_default();
    assert!(status.success(), "{what}: {status:?}: {}", said());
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
