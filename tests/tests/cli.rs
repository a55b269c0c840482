//! Bad input to the command line gets a clear error naming the problem, and no run directory
//! content is lost.

use apex_tests::{apex, short_run, text};
use std::time::Duration;

const LIMIT: Duration = Duration::from_secs(60);

fn fails_with(args: &[&str], needle: &str) {
    let out = apex(args, LIMIT);
    assert!(!out.status.success(), "apex {args:?} should fail");
    let err = text(&out.stderr);
    assert!(
        err.contains(needle),
        "apex {args:?}: expected `{needle}` in:\n{err}"
    );
}

#[test]
fn bad_flags_and_configs_name_the_problem() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("r");
    let run_s = run.to_str().unwrap();
    fails_with(
        &["train", "--env", "Pendulum-v9", "--run-dir", run_s],
        "Pendulum-v9",
    );
    fails_with(
        &["train", "--units", "0", "--run-dir", run_s],
        "actor.units",
    );
    fails_with(&["train", "--units=-3", "--run-dir", run_s], "--units");
    fails_with(&["train", "--algo", "ppo", "--run-dir", run_s], "ppo");
    fails_with(&["train", "--arch", "cnn", "--run-dir", run_s], "cnn");
    let cfg = dir.path().join("run.toml");
    std::fs::write(&cfg, "batch_size = 64\n[critic]\nwidth = 3\n").unwrap();
    fails_with(&["train", "--config", cfg.to_str().unwrap()], "width");
    std::fs::write(&cfg, "gamma = 2.0\n").unwrap();
    fails_with(&["train", "--config", cfg.to_str().unwrap()], "gamma");
    // A replay that cannot fit in memory, in either mode: refused at start, with the numbers.
    std::fs::write(&cfg, "replay_capacity = 1000000000000\n").unwrap();
    let big = cfg.to_str().unwrap();
    let run2 = dir.path().join("r2");
    fails_with(
        &[
            "train",
            "--no-apex",
            "--config",
            big,
            "--run-dir",
            run2.to_str().unwrap(),
        ],
        "lower the capacity",
    );
    std::fs::write(&cfg, "[prioritized]\ncapacity = 1000000000000\n").unwrap();
    let run3 = dir.path().join("r3");
    fails_with(
        &[
            "train",
            "--config",
            big,
            "--run-dir",
            run3.to_str().unwrap(),
        ],
        "lower the capacity",
    );
    fails_with(
        &["train", "--config", "/nonexistent/run.toml"],
        "/nonexistent/run.toml",
    );
    fails_with(&["eval", "--run-dir", "/nonexistent/run"], "checkpoint");
    fails_with(
        &["train", "--resume", dir.path().to_str().unwrap()],
        "no checkpoint",
    );
}

#[test]
fn an_existing_run_is_never_overwritten() {
    let (_dir, run) = short_run(200);
    let run_s = run.to_str().unwrap();
    let before = std::fs::read(run.join("checkpoint/model.safetensors")).unwrap();
    fails_with(&["train", "--steps", "200", "--run-dir", run_s], "--resume");
    assert_eq!(
        std::fs::read(run.join("checkpoint/model.safetensors")).unwrap(),
        before
    );
}

#[test]
fn envs_lists_the_registry() {
    let out = apex(&["envs"], LIMIT);
    assert!(out.status.success());
    let s = text(&out.stdout);
    assert!(
        s.contains("Pendulum-v1") && s.contains("MountainCarContinuous-v0"),
        "{s}"
    );
}
