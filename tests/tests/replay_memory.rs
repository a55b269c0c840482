//! A replay's memory at a restart: one whose full capacity needs 60 % of its memory cgroup's
//! limit comes back after a kill -9 with every row (recovery streams the segments into the
//! replay instead of holding them beside it), and one that would not fit is refused at its
//! start with the numbers, before it takes any memory.

use apex_proto::Transitions;
use apex_proto::wire::TransitionBatch;
use apex_replay::PrioritizedReplay;
use apex_replay::segments::{self, Persist, PersistConfig, SegmentMeta};
use apex_telemetry::{Metrics, fetch, scrape_value};
use apex_tests::{
    Child, MemoryCgroup, bin, pendulum_replay_files, read_json, signal, test_run_id, text, wait_for,
};
use std::path::Path;
use std::process::Command;
use std::time::Duration;

/// Two million Pendulum transitions: 106 MiB of records and sum tree when full, far more than
/// the process around them, so the cgroup's limit is mostly the replay's.
const CAPACITY: usize = 2_000_000;
const BATCH: usize = 2000;

/// Segments of `rows` transitions in `dir/replay/`, as a replay of this run writes them.
fn write_segments(dir: &Path, spec: &apex_proto::RunSpec, rows: usize) {
    let meta = SegmentMeta {
        obs_dim: spec.obs_dim(),
        act_dim: spec.act_dim(),
        env: spec.env_id.clone(),
        spec_hash: spec.hash(),
    };
    // A queue that holds everything: the test writes faster than a disk would be asked to.
    let persist = PersistConfig {
        queue_s: 3600.0,
        queue_bytes: 4 << 30,
        ..PersistConfig::default()
    };
    let cfg = apex_replay::PrioritizedConfig {
        capacity: CAPACITY,
        ..Default::default()
    };
    let metrics = Metrics::new();
    let seg_dir = dir.join(segments::DIR);
    let mut p = Persist::start(&seg_dir, &persist, &cfg, meta, None, &metrics).unwrap();
    let (d, a) = (spec.obs_dim(), spec.act_dim());
    for b in 0..rows / BATCH {
        let obs: Vec<f32> = (0..BATCH * d).map(|i| (b * BATCH * d + i) as f32).collect();
        let reward: Vec<f32> = (0..BATCH).map(|i| (b * BATCH + i) as f32).collect();
        let batch = TransitionBatch {
            actor: 0,
            stream: 1,
            seq: b as u64,
            rows: Transitions {
                obs: &obs,
                action: &vec![0.5; BATCH * a],
                reward: &reward,
                next_obs: &obs,
                terminated: &vec![0; BATCH],
                truncated: &vec![0; BATCH],
            },
            priority: None,
        };
        p.append((b * BATCH) as u64, &batch);
    }
    // Dropped, not closed: no priorities file, as a replay killed before its first rewrite.
    drop(p);
}

/// `apex-replay --resume` of `dir` inside `cgroup`, its log in `dir/replay.log`.
fn replay_in(cgroup: &MemoryCgroup, dir: &Path, id: &str) -> Command {
    let mut cmd = cgroup.command(&bin("apex-replay"));
    cmd.arg("--run-dir")
        .arg(dir)
        .args(["--run-id", id, "--resume"])
        .env("RUST_LOG", "warn")
        // A backtrace of the refusal would read the binary's debug info: 100s of MiB, more
        // than the small cgroup has.
        .env_remove("RUST_BACKTRACE")
        .env_remove("RUST_LIB_BACKTRACE")
        .stderr(std::fs::File::create(dir.join("replay.log")).unwrap());
    cmd
}

/// Waits until the replay in `dir` serves metrics with every row of its capacity back.
fn serving_full(dir: &Path, server: &mut Child) {
    wait_for("the replay to recover", Duration::from_secs(120), || {
        if let Ok(Some(status)) = server.0.try_wait() {
            let log = std::fs::read_to_string(dir.join("replay.log")).unwrap_or_default();
            panic!("the replay exited while recovering ({status}): {log}");
        }
        let addr = apex_process::endpoint(dir, "replay")?;
        let page = fetch(addr, "/metrics").ok()?;
        (scrape_value(&page, "apex_replay_size")? == CAPACITY as f64).then_some(())
    });
}

#[test]
fn a_replay_needing_60_percent_of_its_memory_limit_restarts_after_kill_9_and_one_too_large_is_refused()
 {
    let dir = tempfile::tempdir().unwrap();
    let id = test_run_id("memory");
    let spec = pendulum_replay_files(dir.path(), CAPACITY, "");
    // A tenth more than the capacity: the oldest segment's rows are evicted at recovery.
    write_segments(dir.path(), &spec, CAPACITY + CAPACITY / 10);
    let need = PrioritizedReplay::bytes_when_full(CAPACITY, spec.obs_dim(), spec.act_dim());
    let cgroup = MemoryCgroup::new("replay60", need * 10 / 6);

    // Recovered once, killed, recovered again from what the killed one left.
    let mut first = Child::spawn(&mut replay_in(&cgroup, dir.path(), &id));
    serving_full(dir.path(), &mut first);
    signal(first.0.id(), "-9");
    let _ = first.0.wait();
    std::fs::remove_file(dir.path().join("endpoints").join("replay.metrics")).unwrap();
    let mut second = Child::spawn(&mut replay_in(&cgroup, dir.path(), &id));
    serving_full(dir.path(), &mut second);
    let status = second.terminate(Duration::from_secs(30));
    assert!(status.is_some_and(|s| s.success()), "{status:?}");
    let stats = read_json(dir.path(), "replay-stats.json");
    let recovery = &stats["recovery"];
    assert_eq!(recovery["rows_restored"], CAPACITY as u64, "{stats}");
    assert_eq!(recovery["keys_missing"], 0, "{stats}");

    // Half the memory it needs: refused at the start, saying how much it needs and has.
    let small = MemoryCgroup::new("replay30", need / 2);
    let out = replay_in(&small, dir.path(), &id)
        .stderr(std::process::Stdio::piped())
        .output()
        .unwrap();
    let log = text(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "refused, not killed: {log}");
    assert!(
        log.contains(&format!("needs {} MiB", need >> 20))
            && log.contains("MiB of memory available"),
        "{log}"
    );
}
