//! A checkpoint written by one `apex train` process restores, in other processes, to exactly the
//! policy that was saved, and `--resume` continues the run's counters.

use apex_learner::checkpoint::{self, TrainState};
use apex_learner::metrics;
use apex_tests::{Child, DiskFull, Tmpfs, apex, short_run, text};
use std::path::{Path, PathBuf};
use std::time::Duration;

const LIMIT: Duration = Duration::from_secs(300);

fn state(run: &Path) -> TrainState {
    let s = std::fs::read_to_string(run.join("checkpoint/state.json")).unwrap();
    serde_json::from_str(&s).unwrap()
}

#[test]
fn checkpoint_restores_bit_identical_actions_and_resume_continues() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let run_s = run.to_str().unwrap();
    let train = [
        "train",
        "--no-apex",
        "--steps",
        "1500",
        "--seed",
        "3",
        "--run-dir",
        run_s,
        "--quiet",
    ];
    let out = apex(&train, LIMIT);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let first = state(&run);
    assert_eq!(first.env_steps, 1500);
    assert!(first.grad_steps > 0 && first.probe.obs.len() == 8 * 3);

    // This test process is a new process: load and act on the probe observations.
    let ckpt = run.join("checkpoint");
    let cfg = checkpoint::config(&ckpt).unwrap();
    let restored = checkpoint::load(&ckpt, &cfg, 3, 1, apex_nets::device(cfg.device).unwrap())
        .expect("checkpoint loads and its probe verifies");
    let actions = restored.agent.policy().act(&first.probe.obs, None);
    assert_eq!(
        actions.iter().map(|a| a.to_bits()).collect::<Vec<_>>(),
        first
            .probe
            .actions
            .iter()
            .map(|a| a.to_bits())
            .collect::<Vec<_>>(),
        "restored actions must be bit-identical"
    );

    // And so does a third process, twice, with the same returns.
    let eval = ["eval", "--run-dir", run_s, "--episodes", "3"];
    let (a, b) = (apex(&eval, LIMIT), apex(&eval, LIMIT));
    assert!(a.status.success(), "{}", text(&a.stderr));
    assert!(
        text(&a.stdout).contains("probe verified"),
        "{}",
        text(&a.stdout)
    );
    assert_eq!(text(&a.stdout), text(&b.stdout));

    let resume = ["train", "--resume", run_s, "--steps", "2500", "--quiet"];
    let out = apex(&resume, LIMIT);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let second = state(&run);
    assert_eq!(second.env_steps, 2500);
    assert_eq!(
        second.grad_steps,
        first.grad_steps + 1000,
        "one update per env step"
    );
    assert!(second.episodes > first.episodes && second.wall_s > first.wall_s);
    let records = metrics::read(&run.join("metrics.jsonl")).unwrap();
    let steps: Vec<u64> = records.iter().map(|r| r.env_steps).collect();
    assert!(
        steps.windows(2).all(|w| w[0] < w[1]),
        "metrics continue: {steps:?}"
    );
    assert_eq!(steps.last(), Some(&2500));
}

#[test]
fn a_damaged_checkpoint_is_refused_with_a_reason() {
    let (_dir, run) = short_run(300);
    let run_s = run.to_str().unwrap();
    let state_path = run.join("checkpoint/state.json");
    let mut s: TrainState =
        serde_json::from_str(&std::fs::read_to_string(&state_path).unwrap()).unwrap();
    s.probe.actions[0] += 0.5;
    std::fs::write(&state_path, serde_json::to_string(&s).unwrap()).unwrap();
    let out = apex(&["eval", "--run-dir", run_s], LIMIT);
    assert!(!out.status.success());
    assert!(text(&out.stderr).contains("probe"), "{}", text(&out.stderr));
    std::fs::remove_file(run.join("checkpoint/model.safetensors")).unwrap();
    let out = apex(
        &["train", "--resume", run_s, "--steps", "600", "--quiet"],
        LIMIT,
    );
    assert!(!out.status.success());
    assert!(
        text(&out.stderr).contains("model.safetensors"),
        "{}",
        text(&out.stderr)
    );
}

#[test]
fn a_run_killed_while_swapping_checkpoints_resumes_from_the_previous_one() {
    let (_dir, run) = short_run(300);
    let run_s = run.to_str().unwrap();
    // The state `checkpoint::save` is in between its two renames.
    std::fs::rename(run.join("checkpoint"), run.join("checkpoint.old")).unwrap();
    let out = apex(
        &["train", "--resume", run_s, "--steps", "600", "--quiet"],
        LIMIT,
    );
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert_eq!(state(&run).env_steps, 600);
    let before = checkpoint::read_state(&run.join("checkpoint.old")).unwrap();
    assert_eq!(
        before.env_steps, 300,
        "the generation before the newest is kept"
    );
}

#[test]
fn a_run_whose_newest_checkpoint_a_power_cut_emptied_resumes_from_the_generation_before() {
    let (_dir, run) = short_run(300);
    let run_s = run.to_str().unwrap();
    let resume = |steps: &str| {
        apex(
            &["train", "--resume", run_s, "--steps", steps, "--quiet"],
            LIMIT,
        )
    };
    let out = resume("600");
    assert!(out.status.success(), "{}", text(&out.stderr));
    // What a power cut before the data reached the disk leaves: the newest checkpoint's
    // files there, empty.
    for f in std::fs::read_dir(run.join("checkpoint")).unwrap() {
        std::fs::File::create(f.unwrap().path()).unwrap();
    }
    let out = apex(&["eval", "--run-dir", run_s, "--episodes", "1"], LIMIT);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let out = resume("900");
    let err = text(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(
        err.contains("falling back to the generation before it"),
        "{err}"
    );
    // It continued from 300, the generation before: 600 more env steps, one update each.
    let after = state(&run);
    assert_eq!(after.env_steps, 900);
    let records = metrics::read(&run.join("metrics.jsonl")).unwrap();
    assert_eq!(records.last().map(|r| r.env_steps), Some(900));
}

#[test]
fn ctrl_c_ends_a_single_process_run_evaluated_and_checkpointed() {
    let dir = tempfile::tempdir().unwrap();
    let (run, stdout) = (dir.path().join("run"), dir.path().join("stdout"));
    let mut child = apex_tests::Child::spawn(
        std::process::Command::new(apex_tests::apex_bin())
            .args(["train", "--no-apex", "--quiet", "--run-dir"])
            .arg(&run)
            .env("RUST_LOG", "warn")
            .stdout(std::fs::File::create(&stdout).unwrap()),
    );
    let metrics = run.join("metrics.jsonl");
    apex_tests::wait_for("the first evaluation", LIMIT, || {
        let text = std::fs::read_to_string(&metrics).ok()?;
        (text.lines().count() >= 1).then_some(())
    });
    let pid = child.0.id().to_string();
    std::process::Command::new("kill")
        .args(["-INT", &pid])
        .status()
        .unwrap();
    let status = apex_tests::wait_for("apex to exit", LIMIT, || child.0.try_wait().ok().flatten());
    assert!(status.success(), "{status:?}");
    let printed = std::fs::read_to_string(&stdout).unwrap();
    assert!(printed.starts_with("done:"), "{printed}");
    let saved = state(&run);
    let last = std::fs::read_to_string(&metrics).unwrap();
    let last: serde_json::Value = serde_json::from_str(last.lines().last().unwrap()).unwrap();
    assert!(
        saved.env_steps < 15_000,
        "Ctrl-C did not stop the run early"
    );
    assert_eq!(
        last["env_steps"], saved.env_steps,
        "final evaluation at the stop"
    );
}

/// `apex train --no-apex --steps STEPS` on a tmpfs, checkpointing every 1500 env steps.
fn train_on_tmpfs(fs: &Tmpfs, outside: &Path, steps: &str) -> (Child, PathBuf, PathBuf) {
    let config = "checkpoint_every = 1500\neval_every = 1000\n";
    apex_tests::train_on_tmpfs(fs, outside, config, &["--no-apex", "--steps", steps])
}

#[test]
fn a_full_disk_fails_checkpoints_but_not_training_and_the_last_good_one_stays() {
    let fs = Tmpfs::mount("64m");
    let outside = tempfile::tempdir().unwrap();
    let log = outside.path().join("stderr");
    let (mut child, run, filler) = train_on_tmpfs(&fs, outside.path(), "9000");
    let full = DiskFull::hold(&filler);
    apex_tests::wait_for("a checkpoint to fail", LIMIT, || {
        let text = std::fs::read_to_string(&log).ok()?;
        text.contains("checkpoint not written").then_some(())
    });
    // While the disk is full, the last good checkpoint is in place and loads.
    assert!(
        !run.join("checkpoint.tmp").exists(),
        "the partial copy is removed"
    );
    let dir = checkpoint::find(&run).expect("a checkpoint");
    let restored = checkpoint::restore(&dir).expect("the last good checkpoint loads");
    assert!(restored.state.env_steps >= 1500 && restored.state.env_steps < 9000);
    full.release();
    let status = apex_tests::wait_for("apex to exit", LIMIT, || child.0.try_wait().ok().flatten());
    let err = std::fs::read_to_string(&log).unwrap();
    assert!(status.success(), "{status:?}: {err}");
    assert!(
        err.contains("checkpoint.tmp"),
        "the error names the file: {err}"
    );
    assert_eq!(state(&run).env_steps, 9000, "trained to the end");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("summary.json")).unwrap()).unwrap();
    assert!(summary["write_failures"].as_u64() >= Some(1), "{summary}");
    // Lines that did not fit were left out whole: every line of metrics.jsonl parses.
    let records = metrics::read(&run.join("metrics.jsonl")).expect("no broken line");
    assert!(records.last().is_some_and(|r| r.env_steps == 9000));
}

#[test]
fn a_final_checkpoint_onto_a_disk_that_stays_full_fails_clearly_and_the_last_good_one_loads() {
    let fs = Tmpfs::mount("64m");
    let outside = tempfile::tempdir().unwrap();
    let (mut child, run, filler) = train_on_tmpfs(&fs, outside.path(), "3000");
    let _full = DiskFull::hold(&filler);
    let status = apex_tests::wait_for("apex to exit", LIMIT, || child.0.try_wait().ok().flatten());
    let err = std::fs::read_to_string(outside.path().join("stderr")).unwrap();
    assert!(!status.success(), "{err}");
    assert!(
        err.contains("final checkpoint was not written") && err.contains("checkpoint.tmp"),
        "the error says what and where: {err}"
    );
    // Tried again before giving up (the disk might have been freed).
    assert!(
        err.matches("final checkpoint not written").count() >= 2,
        "{err}"
    );
    assert!(
        !run.join("checkpoint.tmp").exists(),
        "the partial copy is removed"
    );
    let dir = checkpoint::find(&run).expect("a checkpoint");
    let restored = checkpoint::restore(&dir).expect("the last good checkpoint loads");
    assert!((1500..3000).contains(&restored.state.env_steps));
}
