//! The distributed mode end to end, with real processes: `apex train` starts a replay server,
//! a learner and two actor processes over shared memory, and the run learns Pendulum-v1.

use apex_process::endpoint;
use apex_telemetry::{fetch, scrape_value};
use apex_tests::{
    Child, FLUSH_EVERY_S, apex, apex_bin, check_accounts, kill_test_config, pid_of, pids_with_args,
    read_json, signal, text, wait_for,
};
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

const TARGET: f64 = -250.0;

/// The run's outcome as the learner and the replay recorded it.
fn check_run(run: &std::path::Path, hellos: u64) -> f64 {
    let summary = read_json(run, "summary.json");
    let best = summary["best_eval_return"]
        .as_f64()
        .expect("an evaluation ran");
    assert!(best >= TARGET, "best eval return {best} < {TARGET}");
    let env_steps = summary["env_steps"].as_u64().unwrap();
    let stats = read_json(run, "replay-stats.json");
    // Every transition an actor sent is in the replay (capacity 1M: nothing evicted), and
    // nothing was refused, not even around a killed actor.
    assert_eq!(stats["rejected"], 0, "{stats}");
    assert_eq!(stats["evicted"], 0, "{stats}");
    assert_eq!(stats["transitions_received"], stats["size"], "{stats}");
    assert!(
        stats["transitions_received"].as_u64().unwrap() >= env_steps,
        "{stats}"
    );
    assert_eq!(stats["actor_hellos"], hellos, "{stats}");
    best
}

/// Starts `apex train --actors 2` in `run` and returns once its learner has done `grad_steps`.
fn start_run(run: &std::path::Path, grad_steps: f64) -> Child {
    let launcher = Child::spawn(
        Command::new(apex_bin())
            .args(["train", "--actors", "2", "--quiet", "--run-dir"])
            .arg(run)
            .env("RUST_LOG", "warn"),
    );
    let learner = wait_for("the learner's metrics", Duration::from_secs(60), || {
        endpoint(run, "learner")
    });
    wait_for("the learner to train", Duration::from_secs(300), || {
        let page = fetch(learner, "/metrics").ok()?;
        (scrape_value(&page, "apex_learner_grad_steps_total")? >= grad_steps).then_some(())
    });
    launcher
}

#[test]
fn replay_learner_and_two_actors_learn_pendulum() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let start = Instant::now();
    let out = apex(
        &[
            "train",
            "--actors",
            "2",
            "--quiet",
            "--run-dir",
            run.to_str().unwrap(),
        ],
        Duration::from_secs(900),
    );
    assert!(out.status.success(), "{}", text(&out.stderr));
    let best = check_run(&run, 2);
    eprintln!(
        "distributed Pendulum-v1 (2 actors): best {best:.1} in {:.0} s",
        start.elapsed().as_secs_f64()
    );
}

/// The processes of actor 0 of the run in `run`.
fn actors_0(run: &str) -> Vec<u32> {
    let in_run = pids_with_args(&["--run-dir", run]);
    let pids = pids_with_args(&["--actor-id", "0"]);
    pids.into_iter().filter(|p| in_run.contains(p)).collect()
}

#[test]
fn a_killed_actor_is_restarted_and_the_run_still_learns() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let run_s = run.to_str().unwrap().to_string();
    // Mid-run: the learner is training on the actors' data.
    let mut launcher = start_run(&run, 500.0);
    let victim = actors_0(&run_s);
    assert_eq!(victim.len(), 1, "one actor 0: {victim:?}");
    signal(victim[0], "-9");
    let replacement = wait_for("a restarted actor 0", Duration::from_secs(60), || {
        let pids = actors_0(&run_s);
        pids.iter().any(|p| *p != victim[0]).then_some(pids)
    });
    assert!(!replacement.contains(&victim[0]));
    let status = wait_for("the run to finish", Duration::from_secs(900), || {
        launcher.0.try_wait().ok().flatten()
    });
    assert!(status.success(), "{status:?}");
    // Two actors plus the replacement said hello.
    check_run(&run, 3);
}

#[test]
fn ctrl_c_during_a_restarts_back_off_stops_the_run_without_restarting_it() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let run_s = run.to_str().unwrap().to_string();
    let mut launcher = start_run(&run, 100.0);
    let actor0 = || actors_0(&run_s).first().copied();
    // Four crashes, each restarted after its back-off (0.2, 0.4, 0.8, 1.6 s); the fifth's is
    // 3.2 s, and Ctrl-C comes inside it.
    for _ in 0..4 {
        let victim = wait_for("actor 0", Duration::from_secs(60), actor0);
        signal(victim, "-9");
        wait_for("actor 0 restarted", Duration::from_secs(60), || {
            actor0().filter(|&p| p != victim)
        });
    }
    let victim = wait_for("actor 0", Duration::from_secs(60), actor0);
    signal(victim, "-9");
    // The launcher reaps the exit and starts its back-off in one pass of its loop.
    wait_for(
        "the launcher to take actor 0's exit",
        Duration::from_secs(10),
        || (!Path::new(&format!("/proc/{victim}")).exists()).then_some(()),
    );
    signal(launcher.0.id(), "-INT");
    let status = wait_for("the run to stop", Duration::from_secs(120), || {
        if let Some(p) = actor0().filter(|&p| p != victim) {
            panic!("actor 0 was restarted ({p}) after the stop");
        }
        launcher.0.try_wait().ok().flatten()
    });
    assert!(status.success(), "{status:?}");
    let summary = read_json(&run, "summary.json");
    assert_eq!(summary["restarts"]["actors"], 4, "{summary}");
}

#[test]
fn ctrl_c_stops_every_process_with_a_final_checkpoint_and_the_run_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let run_s = run.to_str().unwrap().to_string();
    let mut launcher = start_run(&run, 200.0);
    signal(launcher.0.id(), "-INT");
    let status = wait_for("the run to stop", Duration::from_secs(120), || {
        launcher.0.try_wait().ok().flatten()
    });
    assert!(status.success(), "{status:?}");
    assert!(run.join("checkpoint/model.safetensors").exists());
    let summary = read_json(&run, "summary.json");
    assert!(summary["grad_steps"].as_u64().unwrap() >= 200, "{summary}");
    assert!(
        run.join("replay-stats.json").exists(),
        "the replay stopped cleanly"
    );
    let left = pids_with_args(&["--run-dir", run_s.as_str()]);
    assert!(left.is_empty(), "processes left behind: {left:?}");
    // The checkpoint is a usable one.
    let out = apex(
        &["eval", "--run-dir", &run_s, "--episodes", "2"],
        Duration::from_secs(60),
    );
    assert!(out.status.success(), "{}", text(&out.stderr));

    // And the run continues where it stopped: distributed again, its counters and its replay.
    let first_stats = read_json(&run, "replay-stats.json");
    let steps = summary["env_steps"].as_u64().unwrap() + 2000;
    resume(&run_s, steps);
    let resumed = read_json(&run, "summary.json");
    assert!(resumed["env_steps"].as_u64().unwrap() >= steps, "{resumed}");
    assert!(
        resumed["grad_steps"].as_u64() > summary["grad_steps"].as_u64(),
        "the grad-step counter continues: {summary} then {resumed}"
    );
    let stats = read_json(&run, "replay-stats.json");
    let (before, now, new) = (
        first_stats["size"].as_u64().unwrap(),
        stats["size"].as_u64().unwrap(),
        stats["transitions_received"].as_u64().unwrap(),
    );
    assert!(new > 0, "{stats}");
    assert_eq!(
        now,
        before + new,
        "the first session's transitions came back: {stats}"
    );
    assert!(
        !run.join("checkpoint/replay.safetensors").exists(),
        "a distributed checkpoint holds no replay of its own"
    );
}

/// `apex train --resume run --steps steps`, which must succeed.
fn resume(run: &str, steps: u64) {
    let steps = steps.to_string();
    let args = ["train", "--resume", run, "--steps", &steps, "--quiet"];
    let out = apex(&args, Duration::from_secs(600));
    assert!(out.status.success(), "{}", text(&out.stderr));
}

/// Transitions the run's replay has taken, from its `/metrics`.
fn replay_received(run: &std::path::Path) -> Option<f64> {
    let page = fetch(endpoint(run, "replay")?, "/metrics").ok()?;
    scrape_value(&page, "apex_replay_transitions_received_total")
}

/// Starts `apex train --actors 2` in `dir/run` with a checkpoint every 1000 env steps and
/// `extra` config, and returns once the first is written.
fn start_checkpointed_run(
    dir: &std::path::Path,
    extra: &str,
) -> (Child, std::path::PathBuf, String) {
    let (launcher, run, run_s) = launch_with(dir, &format!("checkpoint_every = 1000\n{extra}"));
    wait_for("a periodic checkpoint", Duration::from_secs(300), || {
        run.join("checkpoint/state.json").exists().then_some(())
    });
    (launcher, run, run_s)
}

/// `apex train --actors 2` in `dir/run` with `config` as its `--config` file.
fn launch_with(dir: &std::path::Path, config: &str) -> (Child, std::path::PathBuf, String) {
    let run = dir.join("run");
    let run_s = run.to_str().unwrap().to_string();
    let cfg = dir.join("run.toml");
    std::fs::write(&cfg, config).unwrap();
    let launcher = Child::spawn(
        Command::new(apex_bin())
            .args(["train", "--actors", "2", "--quiet", "--run-dir", &run_s])
            .arg("--config")
            .arg(&cfg)
            .env("RUST_LOG", "warn"),
    );
    (launcher, run, run_s)
}

/// Waits for the run to end, which it must do successfully.
fn finishes(launcher: &mut Child) {
    let status = wait_for("the run to finish", Duration::from_secs(600), || {
        launcher.0.try_wait().ok().flatten()
    });
    assert!(status.success(), "{status:?}");
}

#[test]
fn a_replay_killed_with_sigkill_is_restarted_from_its_segments_and_the_run_reaches_its_target() {
    let dir = tempfile::tempdir().unwrap();
    let (mut launcher, run, run_s) = start_checkpointed_run(dir.path(), &kill_test_config());
    let at = read_json(&run, "checkpoint/state.json");
    let replay = pid_of(&run_s, "apex-replay").expect("the run's replay server");
    // The replay's intake over the last second before the kill: what one flush interval holds.
    let before = replay_received(&run).expect("the replay's metrics");
    std::thread::sleep(Duration::from_secs(1));
    let taken = replay_received(&run).expect("the replay's metrics");
    signal(replay, "-9");
    // The launcher restarts it from its segments; the learner and the actors wait for it, and
    // the run goes on to its end and its target.
    finishes(&mut launcher);
    let summary = read_json(&run, "summary.json");
    assert!(
        summary["grad_steps"].as_u64() > at["grad_steps"].as_u64(),
        "{summary}"
    );
    let best = summary["best_eval_return"].as_f64().unwrap();
    assert!(
        best >= TARGET,
        "best eval return {best} < {TARGET}: {summary}"
    );
    assert!(!run.join("checkpoint/replay.safetensors").exists());
    let stats = read_json(&run, "replay-stats.json");
    let recovery = &stats["recovery"];
    let restored = recovery["rows_restored"].as_f64().unwrap();
    let rate = taken - before;
    let lost = taken - restored;
    eprintln!(
        "taken by the kill ≥ {taken}, restored {restored}, lost {lost} (intake {rate}/s, flush every {FLUSH_EVERY_S} s); {stats}"
    );
    // Rows taken after the last scrape may be restored too (lost < 0); never more than a
    // flush interval's intake and the scrape-to-kill moment are missing.
    assert!(lost <= rate * (FLUSH_EVERY_S + 0.5) + 256.0, "{stats}");
    // At most the chunk being written when the replay died, in its newest segment, is cut off.
    let damaged = recovery["damaged"].as_array().unwrap();
    assert!(restored > 0.0 && damaged.len() <= 1, "{stats}");
    assert_eq!(recovery["keys_missing"], 0, "{stats}");
    assert_eq!(recovery["keys_before_oldest"], 0, "{stats}");
    assert_eq!(
        stats["size"].as_f64().unwrap(),
        restored + stats["transitions_received"].as_f64().unwrap(),
        "{stats}"
    );
    let persisted = &stats["persistence"];
    assert_eq!(persisted["not_persisted"], 0, "{stats}");
    assert_eq!(persisted["write_failures"], 0, "{stats}");
    // The learner told the new replay by its status and asked it again for what the dead one
    // held; the actors were asked to send again.
    let learner_log = std::fs::read_to_string(run.join("logs/learner.log")).unwrap_or_default();
    assert!(
        learner_log.contains("the replay restarted"),
        "{learner_log}"
    );
    // Both actors went on into the new replay (none was starved of it and restarted), and
    // every row they collected is accounted for.
    assert_eq!(summary["restarts"]["actors"], 0, "{summary}");
    check_accounts(&stats, &[0, 1].map(|n| run.join(format!("actor-{n}.json"))));
}

#[test]
fn a_run_killed_whole_before_its_first_checkpoint_resumes_from_its_segments() {
    let dir = tempfile::tempdir().unwrap();
    let (_launcher, run, run_s) = launch_with(dir.path(), "[persistence]\nflush_every_s = 0.5\n");
    wait_for("rows on disk", Duration::from_secs(120), || {
        let page = fetch(endpoint(&run, "replay")?, "/metrics").ok()?;
        (scrape_value(&page, "apex_replay_persisted_total")? >= 1000.0).then_some(())
    });
    // A power cut: every process at once, long before the first periodic checkpoint. All are
    // stopped first: killed one by one, the launcher's death would SIGTERM (PDEATHSIG) a
    // learner not yet killed, which then writes its final checkpoint.
    let pids: Vec<String> = pids_with_args(&["--run-dir", run_s.as_str()])
        .iter()
        .map(u32::to_string)
        .collect();
    for sig in ["-STOP", "-9"] {
        let _ = Command::new("kill").arg(sig).args(&pids).status();
    }
    wait_for(
        "the run's processes to die",
        Duration::from_secs(10),
        || {
            pids_with_args(&["--run-dir", run_s.as_str()])
                .is_empty()
                .then_some(())
        },
    );
    assert!(apex_learner::checkpoint::find(&run).is_none());
    // The replay comes back with its rows, the learner starts afresh on them.
    resume(&run_s, 3000);
    let summary = read_json(&run, "summary.json");
    assert!(summary["env_steps"].as_u64().unwrap() >= 3000, "{summary}");
    let stats = read_json(&run, "replay-stats.json");
    let restored = stats["recovery"]["rows_restored"].as_u64().unwrap();
    assert!(restored >= 1000, "{stats}");
    assert_eq!(
        stats["size"].as_u64().unwrap(),
        restored + stats["transitions_received"].as_u64().unwrap(),
        "{stats}"
    );
}

/// Resident memory of process `pid`, in bytes (`None` once it is gone).
fn rss(pid: u32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let kib: u64 = status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))?
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()?;
    Some(kib * 1024)
}

#[test]
fn a_replay_stopped_for_twelve_seconds_holds_the_run_back_within_bounds_and_it_finishes() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let run_s = run.to_str().unwrap().to_string();
    let mut launcher = start_run(&run, 200.0);
    let replay = pid_of(&run_s, "apex-replay").expect("the run's replay server");
    let pids = pids_with_args(&["--run-dir", run_s.as_str()]);
    assert_eq!(
        pids.len(),
        5,
        "launcher, replay, learner, two actors: {pids:?}"
    );
    signal(replay, "-STOP");
    let before: Vec<u64> = pids.iter().map(|&p| rss(p).unwrap()).collect();
    // Longer than a sender gives up on a receiver that takes nothing (10 s): the learner's
    // priorities and requests and the actors' batches wait for a stopped replay instead.
    std::thread::sleep(Duration::from_secs(12));
    // Everyone waits: nobody died, nobody's memory grew beyond its bounded queues.
    let after: Vec<Option<u64>> = pids.iter().map(|&p| rss(p)).collect();
    signal(replay, "-CONT");
    for ((pid, b), a) in pids.iter().zip(&before).zip(&after) {
        let a = a.unwrap_or_else(|| panic!("process {pid} died while the replay was stopped"));
        eprintln!(
            "pid {pid}: {} MiB → {} MiB while the replay was stopped",
            b >> 20,
            a >> 20
        );
        assert!(a < b + (64 << 20), "pid {pid} grew from {b} to {a} bytes");
    }
    let status = wait_for("the run to finish", Duration::from_secs(600), || {
        launcher.0.try_wait().ok().flatten()
    });
    assert!(status.success(), "{status:?}");
    let summary = read_json(&run, "summary.json");
    let none = serde_json::json!({"replay": 0, "learner": 0, "actors": 0});
    assert_eq!(summary["restarts"], none, "{summary}");
    // Counts agree: every transition sent is in the replay, once.
    check_run(&run, 2);
}

#[test]
fn a_learner_killed_with_sigkill_is_restarted_from_its_checkpoint_and_the_run_reaches_its_target() {
    let dir = tempfile::tempdir().unwrap();
    let (mut launcher, run, run_s) = start_checkpointed_run(dir.path(), "");
    let learner = pid_of(&run_s, "apex-learner").expect("the run's learner");
    let at = read_json(&run, "checkpoint/state.json");
    signal(learner, "-9");
    finishes(&mut launcher);
    let summary = read_json(&run, "summary.json");
    assert_eq!(summary["restarts"]["learner"], 1, "{summary}");
    let best = summary["best_eval_return"].as_f64().unwrap();
    assert!(
        best >= TARGET,
        "best eval return {best} < {TARGET}: {summary}"
    );
    // The restarted learner's grad-step counter went on from the checkpoint, not from 0.
    let from = at["grad_steps"].as_u64().unwrap();
    let records = apex_learner::metrics::read(&run.join("metrics.jsonl")).unwrap();
    let steps: Vec<u64> = records.iter().map(|r| r.grad_steps).collect();
    let restart = steps
        .windows(2)
        .position(|w| w[1] < w[0])
        .map_or(0, |i| i + 1);
    assert!(
        steps[restart..].iter().all(|&g| g >= from),
        "{steps:?} after a checkpoint at {from}"
    );
    assert!(summary["grad_steps"].as_u64().unwrap() > from, "{summary}");
}

#[test]
fn actors_run_ahead_after_a_warm_up_of_random_steps_and_the_run_ends_at_its_time_limit() {
    // Two env steps per sampled transition: the actors collect far more than the learner
    // trains on, as in the thesis' Ape-X runs. OFENet pre-trains on the 1000 warm-up steps.
    // `eval_every` comes many times a second; the evaluations wait for `eval_min_interval_s`.
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let cfg = dir.path().join("ahead.toml");
    let (min_size, actors, envs, flush_rows) = (1000, 2, 4, 64);
    let eval_gap = 4.0;
    // An actor flushes once a step of its envs brings it to `flush_rows`.
    let flush = flush_rows + envs - 1;
    std::fs::write(
        &cfg,
        format!(
            "random_steps = {min_size}\neval_every = 200\neval_min_interval_s = {eval_gap}\n\
             [actors]\nenvs_per_actor = {envs}\nflush_rows = {flush_rows}\n\
             [rate_limiter]\nmin_size = {min_size}\nsamples_per_insert = 0.5\ntolerance = 4096.0\n"
        ),
    )
    .unwrap();
    let limit = 25.0;
    let args = [
        "train",
        "--actors",
        &actors.to_string(),
        "--steps",
        "100000000",
        "--time",
        "25s",
        "--quiet",
        "--config",
        cfg.to_str().unwrap(),
        "--run-dir",
        run.to_str().unwrap(),
    ];
    let out = apex(&args, Duration::from_secs(300));
    assert!(out.status.success(), "{}", text(&out.stderr));
    let summary = read_json(&run, "summary.json");
    assert_eq!(summary["ended"], "time", "{summary}");
    let wall = summary["wall_s"].as_f64().unwrap();
    assert!(
        (limit..limit + 30.0).contains(&wall),
        "ended after {wall} s of a {limit} s limit"
    );
    assert!(run.join("checkpoint/model.safetensors").exists());
    let stats = read_json(&run, "replay-stats.json");
    // While OFENet pre-trained, the replay took the warm-up and no more random steps.
    let warm_up = stats["trained_from"].as_u64().expect("training started");
    assert!(
        (min_size..=min_size + actors * flush).contains(&warm_up),
        "{warm_up} random transitions when the first policy was published: {stats}"
    );
    // Then the actors ran ahead of the learner at the configured ratio (within its tolerance).
    let taken = stats["transitions_received"].as_u64().unwrap() - warm_up;
    let sampled = (summary["grad_steps"].as_u64().unwrap()) * 128;
    assert!(
        taken as f64 >= 1.5 * sampled as f64,
        "{taken} transitions taken for {sampled} sampled: {stats}"
    );
    // The evaluations before the final one are `eval_min_interval_s` apart (the record's
    // time is when one finished, a Pendulum evaluation's few ms after it began).
    let records = apex_learner::metrics::read(&run.join("metrics.jsonl")).unwrap();
    let times: Vec<f64> = records.iter().map(|r| r.wall_s).collect();
    let scheduled = &times[..times.len() - 1];
    assert!(
        scheduled.len() >= 2 && scheduled.windows(2).all(|w| w[1] - w[0] >= eval_gap - 0.5),
        "evaluations at {times:?} s, at most one per {eval_gap} s"
    );
    eprintln!(
        "ahead: warm-up {warm_up}, then {taken} transitions for {sampled} sampled; {wall:.1} s; \
         evaluations at {times:.1?} s"
    );
}

#[test]
fn a_replay_killed_while_the_disk_is_full_comes_back_once_and_the_run_finishes_when_room_returns() {
    use apex_tests::{DiskFull, Tmpfs, metrics_of, train_on_tmpfs};
    const FAILURES: &str = "apex_replay_segment_write_failures_total";
    const PERSISTED: &str = "apex_replay_persisted_total";
    const NOT_PERSISTED: &str = "apex_replay_not_persisted_total";
    let fs = Tmpfs::mount("96m");
    let outside = tempfile::tempdir().unwrap();
    let args = ["--actors", "2", "--steps", "12000"];
    let (mut launcher, run, filler) =
        train_on_tmpfs(&fs, outside.path(), "checkpoint_every = 1000\n", &args);
    let run_s = run.to_str().unwrap().to_string();
    let log = || std::fs::read_to_string(outside.path().join("stderr")).unwrap_or_default();
    let full = DiskFull::hold(&filler);
    let old = pid_of(&run_s, "apex-replay").expect("the run's replay server");
    signal(old, "-9");
    let new = wait_for("the replay's restart", Duration::from_secs(60), || {
        pid_of(&run_s, "apex-replay").filter(|&p| p != old)
    });
    let restarted = Instant::now();
    // The new replay's metrics, from its sockets: on the full disk it cannot record their
    // address (nor write its log). It must stay up throughout.
    let scrape = |when: &str| {
        let now = pid_of(&run_s, "apex-replay");
        assert_eq!(
            now,
            Some(new),
            "the restarted replay died {when}: {}",
            log()
        );
        fetch(metrics_of(new)?, "/metrics").ok()
    };
    let value = |page: &str, series| scrape_value(page, series).unwrap_or(0.0);
    // It takes the actors' batches on the full disk: its segment writes are refused and
    // counted, not fatal.
    let refused = wait_for(
        "the restarted replay's writes to be refused",
        Duration::from_secs(120),
        || {
            let page = scrape("on the full disk")?;
            (value(&page, FAILURES) >= 1.0).then_some(page)
        },
    );
    let refused_after = restarted.elapsed();
    let taken_back = full.release();
    // Room is back: the writer opens a new segment and persists every row from then on.
    let resumed = wait_for(
        "the restarted replay to persist again",
        Duration::from_secs(120),
        || {
            let page = scrape("once room returned")?;
            (value(&page, PERSISTED) > value(&refused, PERSISTED)).then_some(page)
        },
    );
    let status = wait_for("the run to end", Duration::from_secs(300), || {
        launcher.0.try_wait().ok().flatten()
    });
    assert!(status.success(), "{}", log());
    let summary = read_json(&run, "summary.json");
    let once = serde_json::json!({"replay": 1, "learner": 0, "actors": 0});
    assert_eq!(summary["restarts"], once, "{summary}");
    let stats = read_json(&run, "replay-stats.json");
    let p = &stats["persistence"];
    let count = |v: &serde_json::Value| v.as_u64().unwrap() as f64;
    eprintln!(
        "the restarted replay's writes were refused {:.1} s after it started; the hold took back \
         {taken_back} bytes that the run freed; {stats}",
        refused_after.as_secs_f64()
    );
    // Every row it took is persisted or counted as not, and none was refused once room was
    // back: the counts at the first write after the hold are the final ones.
    assert_eq!(
        count(&p["persisted"]) + count(&p["not_persisted"]),
        count(&stats["transitions_received"]),
        "{stats}"
    );
    assert!(count(&p["not_persisted"]) > 0.0, "{stats}");
    assert_eq!(
        count(&p["not_persisted"]),
        value(&resumed, NOT_PERSISTED),
        "{stats}"
    );
    assert_eq!(
        count(&p["write_failures"]),
        value(&resumed, FAILURES),
        "{stats}"
    );
    // The segments grew again.
    let bytes = value(&refused, "apex_replay_segment_bytes");
    assert!(
        count(&p["disk_bytes"]) > bytes,
        "{bytes} bytes when refused: {stats}"
    );
}

#[test]
fn a_final_checkpoint_onto_a_full_disk_ends_the_run_clearly_without_a_learner_restart() {
    use apex_tests::{DiskFull, Tmpfs, train_on_tmpfs};
    let fs = Tmpfs::mount("96m");
    let outside = tempfile::tempdir().unwrap();
    let log = outside.path().join("stderr");
    let args = ["--actors", "2", "--steps", "6000"];
    let (mut launcher, run, filler) =
        train_on_tmpfs(&fs, outside.path(), "checkpoint_every = 1000\n", &args);
    let _full = DiskFull::hold(&filler);
    let status = wait_for("the run to end", Duration::from_secs(300), || {
        launcher.0.try_wait().ok().flatten()
    });
    let err = std::fs::read_to_string(&log).unwrap();
    assert!(!status.success(), "{err}");
    assert!(
        err.contains("could not write its final checkpoint"),
        "the run says why it failed: {err}"
    );
    assert!(
        !err.contains("learner exited: restarting it"),
        "a learner that trained to its end is not trained again into the full disk: {err}"
    );
    let dir = apex_learner::checkpoint::find(&run).expect("a checkpoint");
    let state = apex_learner::checkpoint::read_state(&dir).expect("the last good one reads");
    assert!((1000..6000).contains(&state.env_steps), "{state:?}");
}
