//! `apex train` on a MuJoCo env, in both modes, end to end: the shapes of a 17-dim HalfCheetah
//! reach every process, transitions flow, the learner trains and evaluates. And without
//! MuJoCo's files the error says which command installs them. Needs the `mujoco` feature
//! (scripts/test builds with it).
#![cfg(feature = "mujoco")]

use apex_tests::{apex, apex_bin, read_json, text};
use std::process::Command;
use std::time::Duration;

/// A few thousand steps of HalfCheetah with small networks: a smoke run, not a learning test.
const SMOKE: &str = r#"
env_id = "HalfCheetah-v5"
total_steps = 2500
random_steps = 1000
ofenet_pretrain_steps = 100
eval_every = 2500
eval_episodes = 1
batch_size = 32
ofenet.total_units = 32
ofenet.layers = 4
actor.units = 32
critic.units = 32

[actors]
count = 2
envs_per_actor = 2

[rate_limiter]
min_size = 1000
samples_per_insert = 32.0
tolerance = 32000.0
"#;

fn smoke(extra: &[&str]) -> (tempfile::TempDir, std::path::PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("smoke.toml");
    std::fs::write(&cfg, SMOKE).unwrap();
    let run = dir.path().join("run");
    let mut args = vec!["train", "--quiet", "--config", cfg.to_str().unwrap()];
    args.extend_from_slice(extra);
    args.extend_from_slice(&["--run-dir", run.to_str().unwrap()]);
    let out = apex(&args, Duration::from_secs(300));
    assert!(out.status.success(), "apex {args:?}: {}", text(&out.stderr));
    let spec = read_json(&run, "spec.json");
    assert_eq!(spec["env_id"], "HalfCheetah-v5");
    assert_eq!(
        spec["observation_space"]["low"].as_array().unwrap().len(),
        17
    );
    assert_eq!(spec["observation_space"]["low"][0], "-inf");
    (dir, run)
}

#[test]
fn half_cheetah_trains_in_one_process() {
    let (_dir, run) = smoke(&["--no-apex"]);
    let metrics = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    let last: serde_json::Value =
        serde_json::from_str(metrics.lines().last().expect("an evaluation")).unwrap();
    assert_eq!(last["env_steps"], 2500, "{last}");
    assert!(last["grad_steps"].as_u64().unwrap() > 1000, "{last}");
    assert!(last["eval_return"].as_f64().unwrap().is_finite(), "{last}");
}

#[test]
fn half_cheetah_trains_with_replay_learner_and_actors() {
    let (_dir, run) = smoke(&[]);
    let summary = read_json(&run, "summary.json");
    assert!(summary["env_steps"].as_u64().unwrap() >= 2500, "{summary}");
    assert!(summary["grad_steps"].as_u64().unwrap() > 0, "{summary}");
    assert!(summary["best_eval_return"].as_f64().is_some(), "{summary}");
    let stats = read_json(&run, "replay-stats.json");
    assert_eq!(stats["rejected"], 0, "{stats}");
    assert_eq!(stats["actor_hellos"], 2, "{stats}");
}

#[test]
fn without_mujoco_files_the_error_names_the_setup_command() {
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(apex_bin())
        .args(["train", "--env", "Hopper-v5", "--no-apex", "--run-dir"])
        .arg(dir.path().join("run"))
        .env("APEX_MUJOCO_HOME", dir.path().join("no-mujoco-here"))
        .env("RUST_BACKTRACE", "0")
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = text(&out.stderr);
    assert!(
        err.contains("Hopper") && err.contains("scripts/setup-mujoco"),
        "{err}"
    );
    assert!(!dir.path().join("run").join("checkpoint").exists());
}

/// Runs `program args` with nothing of this machine's MuJoCo: an empty environment (no
/// `LD_LIBRARY_PATH`, no `APEX_MUJOCO_HOME`) and, in a mount namespace of its own, an empty
/// folder over the MuJoCo home that `scripts/setup-mujoco` filled: as on a robot PC.
fn without_this_machines_mujoco(program: &std::path::Path, args: &[&str]) -> std::process::Output {
    let home = apex_envs::mujoco::mujoco_home();
    Command::new("unshare")
        .args(["--mount", "--propagation", "private", "--", "sh", "-c"])
        .arg(r#"mount -t tmpfs apex-hidden "$0" && shift && exec "$@""#)
        .arg(&home)
        .arg("-")
        .arg(program)
        .args(args)
        .env_clear()
        .env("PATH", "/usr/local/bin:/usr/bin:/bin")
        .output()
        .expect("unshare (util-linux)")
}

#[test]
fn a_bundle_trains_half_cheetah_on_a_machine_without_mujoco_or_ld_library_path() {
    let dir = tempfile::tempdir().unwrap();
    let bundle = dir.path().join("apex");
    let target = apex_bin()
        .parent()
        .and_then(|release| release.parent())
        .unwrap()
        .to_path_buf();
    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scripts/bundle");
    let out = Command::new(script)
        .arg("--no-build")
        .arg(&bundle)
        .env("CARGO_TARGET_DIR", &target)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "scripts/bundle: {}",
        text(&out.stderr)
    );
    // The binary as built does not start there: the library is found only through the bundle.
    let lone = without_this_machines_mujoco(&apex_bin(), &["envs"]);
    assert!(!lone.status.success());
    assert!(
        text(&lone.stderr).contains("libmujoco"),
        "{}",
        text(&lone.stderr)
    );
    let cfg = dir.path().join("smoke.toml");
    std::fs::write(&cfg, SMOKE).unwrap();
    let run = dir.path().join("run");
    let apex = bundle.join("bin/apex");
    let args = ["train", "--quiet", "--config", cfg.to_str().unwrap()];
    let out = without_this_machines_mujoco(
        &apex,
        &[&args[..], &["--run-dir", run.to_str().unwrap()]].concat(),
    );
    assert!(out.status.success(), "{}", text(&out.stderr));
    let summary = read_json(&run, "summary.json");
    assert!(summary["env_steps"].as_u64().unwrap() >= 2500, "{summary}");
    assert!(summary["best_eval_return"].as_f64().is_some(), "{summary}");
    // And the actor alone, as a robot PC runs it.
    let actor = without_this_machines_mujoco(&bundle.join("bin/apex-actor"), &["--help"]);
    assert!(actor.status.success(), "{}", text(&actor.stderr));
}
