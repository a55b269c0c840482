use super::*;
use crate::{PrioritizedBatch, PrioritizedConfig, PrioritizedReplay, PriorityState};
use apex_telemetry::Metrics;
use proptest::prelude::*;
use rand::SeedableRng;
use rand::rngs::StdRng;
use std::time::Instant;

const D: usize = 3;
const A: usize = 2;

fn meta() -> SegmentMeta {
    SegmentMeta {
        obs_dim: D,
        act_dim: A,
        env: "Test-v0".into(),
        spec_hash: 0xfeed,
    }
}

fn cfg(capacity: usize) -> PrioritizedConfig {
    PrioritizedConfig {
        capacity,
        ..PrioritizedConfig::default()
    }
}

fn persist_cfg() -> PersistConfig {
    PersistConfig {
        segment_rows: 40,
        flush_every_s: 0.02,
        ..PersistConfig::default()
    }
}

/// Batch `i` of `n` rows: values that name the batch and row, so any misplaced row shows.
fn columns(i: u64, n: usize) -> OwnedRecord {
    let x = |k: usize, j: usize| (i * 1000) as f32 + (j * 10 + k) as f32 * 0.5;
    let col = |w: usize, k: usize, sign: f32| -> Vec<f32> {
        (0..n * w).map(|j| sign * x(k, j)).collect()
    };
    let (obs, action, reward, next_obs) = (
        col(D, 0, 1.0),
        col(A, 1, -1.0),
        col(1, 2, 1.0),
        col(D, 3, 1.0),
    );
    let terminated: Vec<u8> = (0..n).map(|j| (j % 5 == 0) as u8).collect();
    let truncated: Vec<u8> = (0..n).map(|j| (j % 7 == 0) as u8).collect();
    let rows = TransitionBuf::from_columns(obs, action, reward, next_obs, terminated, truncated);
    OwnedRecord {
        first_key: 0,
        seq: i,
        actor: (i % 2) as u32,
        stream: 7,
        rows,
        priority: i
            .is_multiple_of(3)
            .then(|| (0..n).map(|j| 0.1 + j as f32).collect()),
    }
}

/// Inserts `batches` batches of 7 rows into `reference` and through `persist`.
fn feed(reference: &mut PrioritizedReplay, persist: &mut Persist, batches: u64) {
    for i in 0..batches {
        let c = columns(i, 7);
        let b = c.record().batch;
        let key = reference.insert_batch(&b.rows, b.priority).unwrap();
        persist.append(key, &b);
    }
}

fn start(dir: &Path, capacity: usize, recovered: Option<&Recovered>) -> Persist {
    let m = Metrics::new();
    Persist::start(dir, &persist_cfg(), &cfg(capacity), meta(), recovered, &m).unwrap()
}

/// Waits (10 s at most) until the writer's counts satisfy `done`; returns them.
fn writer_until(p: &Persist, done: impl Fn(&PersistStats) -> bool) -> PersistStats {
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let stats = p.stats();
        if done(&stats) {
            return stats;
        }
        assert!(
            Instant::now() < deadline,
            "the writer did not get there: {stats:?}"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// A directory of segments written and closed by a writer that took `batches` batches into a
/// replay of `capacity`; returns it and that replay.
fn written(capacity: usize, batches: u64) -> (tempfile::TempDir, PrioritizedReplay) {
    let dir = tempfile::tempdir().unwrap();
    let mut reference = PrioritizedReplay::new(cfg(capacity), D, A).unwrap();
    let mut p = start(dir.path(), capacity, None);
    feed(&mut reference, &mut p, batches);
    p.close(reference.priority_state());
    (dir, reference)
}

fn same_rows(a: &PrioritizedReplay, b: &PrioritizedReplay) {
    assert_eq!((a.len(), a.inserted()), (b.len(), b.inserted()));
    same_keys_as(a, b);
}

/// The rows `r` holds are the reference's rows of the same keys, bit for bit.
fn same_keys_as(r: &PrioritizedReplay, reference: &PrioritizedReplay) {
    let first = r.inserted() - r.len() as u64;
    let (mut a, mut b) = (crate::Batch::default(), crate::Batch::default());
    let keys: Vec<u64> = (first..r.inserted()).collect();
    r.storage.gather(keys.iter().map(|&k| r.slot(k)), &mut a);
    reference
        .storage
        .gather(keys.iter().map(|&k| reference.slot(k)), &mut b);
    assert_eq!(a, b);
}

#[test]
fn a_closed_replay_comes_back_bit_for_bit_with_its_priorities() {
    let dir = tempfile::tempdir().unwrap();
    let mut reference = PrioritizedReplay::new(cfg(100), D, A).unwrap();
    let mut p = start(dir.path(), 100, None);
    feed(&mut reference, &mut p, 30);
    reference
        .update_priorities(&[200, 205], &[9.0, 0.5])
        .unwrap();
    let stats = p.close(reference.priority_state());
    assert_eq!(
        (stats.persisted, stats.not_persisted, stats.write_failures),
        (210, 0, 0)
    );
    // 210 rows at 42 a segment, capacity 100: the segments wholly before key 110 are gone.
    assert_eq!(stats.rows_on_disk, 126, "{stats:?}");
    let left = list(dir.path()).unwrap();
    assert!(left.iter().all(|(k, _)| *k >= 70), "{left:?}");
    let back = recover(dir.path(), &cfg(100), &meta()).unwrap().unwrap();
    same_rows(&back.replay, &reference);
    assert_eq!(back.replay.priority_state(), reference.priority_state());
    assert_eq!(
        (back.report.rows_restored, back.report.priorities_restored),
        (100, 100)
    );
    assert!(back.report.damaged.is_empty(), "{:?}", back.report.damaged);
    assert_eq!(back.streams, vec![(0, 7, 28), (1, 7, 29)]);
    // Sampled keys name the rows the reference holds under them.
    let mut back = back.replay;
    let (mut x, mut y) = (PrioritizedBatch::default(), crate::Batch::default());
    back.sample(32, &mut StdRng::seed_from_u64(3), &mut x)
        .unwrap();
    let slots = x.keys.iter().map(|&k| reference.slot(k));
    reference
        .storage
        .gather(slots.collect::<Vec<_>>().into_iter(), &mut y);
    assert_eq!(x.batch, y);
}

#[test]
fn a_killed_writer_loses_only_what_it_had_not_flushed() {
    let dir = tempfile::tempdir().unwrap();
    let crashed = tempfile::tempdir().unwrap();
    let mut reference = PrioritizedReplay::new(cfg(1000), D, A).unwrap();
    let mut p = start(dir.path(), 1000, None);
    feed(&mut reference, &mut p, 10);
    let flushed = writer_until(&p, |s| s.persisted >= 70).persisted;
    // The files as a kill -9 leaves them: the open segment has no summary.
    for (_, f) in list(dir.path()).unwrap() {
        std::fs::copy(&f, crashed.path().join(f.file_name().unwrap())).unwrap();
    }
    drop(p);
    assert_eq!(flushed, 70);
    let back = recover(crashed.path(), &cfg(1000), &meta())
        .unwrap()
        .unwrap();
    same_rows(&back.replay, &reference);
    assert!(back.report.damaged.is_empty(), "{:?}", back.report.damaged);

    // Going on from the recovered segments: new rows follow, old segments stay readable.
    let mut p = start(crashed.path(), 1000, Some(&back));
    let mut again = back.replay;
    feed(&mut again, &mut p, 3);
    p.close(again.priority_state());
    let twice = recover(crashed.path(), &cfg(1000), &meta())
        .unwrap()
        .unwrap();
    same_rows(&twice.replay, &again);
}

#[test]
fn a_segment_killed_before_its_first_flush_is_written_anew_and_never_deleted_under_its_rows() {
    let (dir, _) = written(100, 10);
    // A replay killed right after a rotation, before the new segment's first flush: its file
    // is there, with no row in it.
    std::fs::write(dir.path().join(segment_name(70)), b"").unwrap();
    let back = recover(dir.path(), &cfg(100), &meta()).unwrap().unwrap();
    assert_eq!(back.replay.inserted(), 70);
    // The writer goes on at key 70, in a file of that name, past the capacity beyond it.
    let mut p = start(dir.path(), 100, Some(&back));
    let mut again = back.replay;
    feed(&mut again, &mut p, 15);
    assert_eq!(again.inserted(), 175);
    p.close(again.priority_state());
    assert!(
        dir.path().join(segment_name(70)).exists(),
        "keys 70..112 are still held"
    );
    let twice = recover(dir.path(), &cfg(100), &meta()).unwrap().unwrap();
    same_rows(&twice.replay, &again);
    assert_eq!(
        (twice.report.keys_missing, twice.report.keys_before_oldest),
        (0, 0),
        "{:?}",
        twice.report
    );
}

#[test]
fn a_priorities_file_with_a_bad_largest_priority_is_refused_and_the_rows_come_back() {
    let (dir, reference) = written(100, 10);
    let good = reference.priority_state();
    for bad in [f64::NAN, f64::INFINITY, -1.0, 0.0] {
        let state = PriorityState {
            max_priority: bad,
            ..good.clone()
        };
        write_priorities(&dir.path().join(PRIORITIES), &state, cfg(100).alpha).unwrap();
        let back = recover(dir.path(), &cfg(100), &meta()).unwrap().unwrap();
        let said = back.report.damaged.join("\n");
        assert!(said.contains(&format!("max_priority = {bad}")), "{said}");
        // The rows are all there, at their initial or the default largest priority.
        assert_eq!(back.report.rows_restored, 70, "{:?}", back.report);
        assert_eq!(back.report.priorities_restored, 0);
        let largest = back.replay.priority_state().max_priority;
        assert!(largest.is_finite() && largest > 0.0, "{largest}");
    }
}

#[test]
fn keys_near_u64_max_in_a_segment_or_the_priorities_are_refused_and_the_good_rows_come_back() {
    let (dir, reference) = written(100, 10);
    // A record at key u64::MAX - 10, written as the writer writes any.
    let elsewhere = tempfile::tempdir().unwrap();
    let mut p = start(elsewhere.path(), 100, None);
    p.append(u64::MAX - 10, &columns(3, 7).record().batch);
    p.close(
        PrioritizedReplay::new(cfg(100), D, A)
            .unwrap()
            .priority_state(),
    );
    let huge = elsewhere.path().join(segment_name(u64::MAX - 10));
    // Under its own name, and under the name of the key after the good rows.
    std::fs::copy(&huge, dir.path().join(segment_name(u64::MAX - 10))).unwrap();
    std::fs::copy(&huge, dir.path().join(segment_name(70))).unwrap();
    let state = PriorityState {
        first_key: u64::MAX - 10,
        ..reference.priority_state()
    };
    write_priorities(&dir.path().join(PRIORITIES), &state, cfg(100).alpha).unwrap();
    let back = recover(dir.path(), &cfg(100), &meta()).unwrap().unwrap();
    let said = back.report.damaged.join("\n");
    assert_eq!(
        said.matches("past 1152921504606846976").count(),
        2,
        "{said}"
    );
    assert!(
        said.contains(&segment_name(70)) && said.contains(PRIORITIES),
        "{said}"
    );
    assert_eq!(back.report.rows_restored, 70, "{:?}", back.report);
    same_keys_as(&back.replay, &reference);
}

#[test]
fn truncated_and_corrupted_segments_keep_their_good_chunks_and_count_the_rest() {
    let dir = tempfile::tempdir().unwrap();
    let mut reference = PrioritizedReplay::new(cfg(1000), D, A).unwrap();
    let mut p = start(dir.path(), 1000, None);
    // Flushed a batch at a time: many small chunks.
    for i in 1..=6 {
        feed(&mut reference, &mut p, 1);
        writer_until(&p, |s| s.persisted >= 7 * i);
    }
    p.close(reference.priority_state());
    let files = list(dir.path()).unwrap();
    let bytes = std::fs::read(&files[0].1).unwrap();
    let bad = tempfile::tempdir().unwrap();
    let path = bad.path().join(files[0].1.file_name().unwrap());
    let mut restored = Vec::new();
    for cut in (0..bytes.len()).step_by(bytes.len() / 23 + 1) {
        std::fs::write(&path, &bytes[..cut]).unwrap();
        let back = recover(bad.path(), &cfg(1000), &meta()).unwrap().unwrap();
        let r = &back.report;
        assert!(
            r.rows_restored <= 42 && r.rows_restored.is_multiple_of(7),
            "{r:?}"
        );
        // Past the file's magic and header, a cut inside a record is reported; one between
        // records is what a writer killed right after a flush leaves, and nothing is lost.
        let inside_a_record = super::whole_records_end(&bytes[..cut]) != cut;
        if r.rows_restored < 42 && cut > 64 {
            assert_eq!(
                (!r.damaged.is_empty(), r.unreadable_bytes > 0),
                (inside_a_record, inside_a_record),
                "cut at {cut}: {r:?}"
            );
        }
        restored.push(r.rows_restored);
    }
    assert!(restored.windows(2).all(|w| w[0] <= w[1]), "{restored:?}");
    assert!(restored.iter().any(|&n| n > 0 && n < 42), "{restored:?}");
    // A flipped byte in the middle fails that chunk's CRC: the chunks before it stay.
    let mut flipped = bytes.clone();
    let mid = bytes.len() / 2;
    flipped[mid] ^= 0x40;
    std::fs::write(&path, &flipped).unwrap();
    let back = recover(bad.path(), &cfg(1000), &meta()).unwrap().unwrap();
    assert!(back.report.rows_restored < 42, "{:?}", back.report);
    assert!(!back.report.damaged.is_empty());
    // Whichever byte is flipped (a length inside a chunk too, which once made the reader
    // allocate 2e18 bytes and abort): whole batches come back, never more than were written.
    for at in 0..bytes.len() {
        let mut flipped = bytes.clone();
        flipped[at] ^= 0x40;
        std::fs::write(&path, &flipped).unwrap();
        if let Ok(Some(back)) = recover(bad.path(), &cfg(1000), &meta()) {
            let n = back.report.rows_restored;
            assert!(
                n <= 42 && n.is_multiple_of(7),
                "byte {at}: {:?}",
                back.report
            );
        }
    }
}

#[test]
fn segments_of_another_env_are_refused_naming_both() {
    let (dir, _) = written(100, 2);
    let other = SegmentMeta {
        spec_hash: 1,
        ..meta()
    };
    let err = recover(dir.path(), &cfg(100), &other).err().unwrap();
    assert!(
        err.to_string().contains("spec hash 000000000000feed"),
        "{err}"
    );
    assert!(err.to_string().contains("segment-"), "{err}");
}

/// The rows `r` holds under `keys` are the reference's rows of those keys, bit for bit.
fn same_rows_at(r: &PrioritizedReplay, reference: &PrioritizedReplay, keys: &[u64]) {
    let (mut a, mut b) = (crate::Batch::default(), crate::Batch::default());
    r.storage.gather(keys.iter().map(|&k| r.slot(k)), &mut a);
    reference
        .storage
        .gather(keys.iter().map(|&k| reference.slot(k)), &mut b);
    assert_eq!(a, b);
}

#[test]
fn a_gap_in_the_keys_comes_back_as_empty_slots_and_every_other_row_under_its_key() {
    let dir = tempfile::tempdir().unwrap();
    let mut reference = PrioritizedReplay::new(cfg(1000), D, A).unwrap();
    let mut p = start(dir.path(), 1000, None);
    feed(&mut reference, &mut p, 15);
    reference.update_priorities(&[3, 90], &[7.0, 0.25]).unwrap();
    p.close(reference.priority_state());
    // The middle segment (keys 42..84) lost, as after failed writes.
    let files = list(dir.path()).unwrap();
    assert_eq!(files.len(), 3, "{files:?}");
    std::fs::remove_file(&files[1].1).unwrap();
    let back = recover(dir.path(), &cfg(1000), &meta()).unwrap().unwrap();
    let r = &back.report;
    assert_eq!(
        (
            r.rows_read,
            r.keys_missing,
            r.rows_restored,
            r.rows_overlapped
        ),
        (63, 42, 63, 0),
        "{r:?}"
    );
    assert_eq!(r.priorities_restored, 63, "{r:?}");
    let mut back = back.replay;
    assert_eq!((back.len(), back.inserted()), (63, 105));
    let held: Vec<u64> = (0..42).chain(84..105).collect();
    same_rows_at(&back, &reference, &held);
    // The rows keep their priorities (those of the learner's updates too); the gap has none.
    let (got, want) = (back.priority_state(), reference.priority_state());
    for k in 0..105 {
        let p = got.scaled[k];
        match (42..84).contains(&k) {
            true => assert_eq!(p, 0.0, "key {k}"),
            false => assert_eq!(p, want.scaled[k], "key {k}"),
        }
    }
    // Never sampled, and a late update of a key in the gap leaves it empty.
    back.update_priorities(&[50], &[100.0]).unwrap();
    let mut x = PrioritizedBatch::default();
    for seed in 0..20 {
        back.sample(64, &mut StdRng::seed_from_u64(seed), &mut x)
            .unwrap();
        assert!(x.keys.iter().all(|k| !(42..84).contains(k)), "{:?}", x.keys);
        assert!(x.weights.iter().all(|w| w.is_finite() && *w > 0.0));
        same_rows_at(&back, &reference, &x.keys);
    }

    // With room for only the newest 70 keys (35..105): 7 rows, the gap, 21 rows. FIFO
    // eviction then passes the empty slots as it passes rows.
    let mut small = recover(dir.path(), &cfg(70), &meta()).unwrap().unwrap();
    let r = &small.report;
    assert_eq!((r.keys_missing, r.rows_restored), (42, 28), "{r:?}");
    for i in 0..6 {
        let c = columns(100 + i, 7);
        small.replay.insert_batch(&c.rows.rows(), None).unwrap();
    }
    // 42 new keys took the slots of keys 35..77: 7 rows and 35 empty ones.
    assert_eq!(small.replay.len(), 28 + 42 - 7);
    assert_eq!(small.replay.inserted(), 147);

    // The oldest segment lost too: its keys and the gap's are older than every row left,
    // so they are counted as lost before the oldest, not held.
    std::fs::remove_file(&files[0].1).unwrap();
    for (capacity, before) in [(1000, 84), (70, 49)] {
        let back = recover(dir.path(), &cfg(capacity), &meta())
            .unwrap()
            .unwrap();
        let r = &back.report;
        assert_eq!(
            (r.keys_before_oldest, r.keys_missing, r.rows_restored),
            (before, 0, 21),
            "capacity {capacity}: {r:?}"
        );
        assert_eq!((back.replay.len(), back.replay.inserted()), (21, 105));
        let held: Vec<u64> = (84..105).collect();
        same_rows_at(&back.replay, &reference, &held);
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(512))]

    #[test]
    fn any_bytes_decode_to_a_record_or_an_error(data in proptest::collection::vec(any::<u8>(), 0..400)) {
        let _ = OwnedRecord::decode(&data, D, A);
    }

    #[test]
    fn records_round_trip(n in 1usize..20, seq in any::<u64>(), key in 0..MAX_KEY - 20) {
        let mut c = columns(seq % 1000, n);
        c.first_key = key;
        let mut buf = Vec::new();
        c.record().encode(&mut buf);
        prop_assert_eq!(OwnedRecord::decode(&buf, D, A), Ok(c.clone()));
        // Any flipped byte decodes to the same length or is refused; never a panic.
        for i in (0..buf.len()).step_by(7) {
            let mut bad = buf.clone();
            bad[i] ^= 0xff;
            let _ = OwnedRecord::decode(&bad, D, A);
        }
    }

    #[test]
    fn any_file_is_read_or_refused(data in proptest::collection::vec(any::<u8>(), 0..600)) {
        let mut file = mcap::MAGIC.to_vec();
        file.extend_from_slice(&data);
        let _ = read_segment(Path::new("fuzz.mcap"), &file, &meta());
        let _ = read_segment(Path::new("fuzz.mcap"), &data, &meta());
    }
}

/// A writer of `persist` whose first segment lies on a disk that is always full takes 3
/// batches, and 2 more once its pause is over; returns its counts, what came back, and the
/// replay it fed.
fn on_a_full_first_segment(
    persist: &PersistConfig,
) -> (PersistStats, Recovered, PrioritizedReplay) {
    let dir = tempfile::tempdir().unwrap();
    std::os::unix::fs::symlink("/dev/full", dir.path().join(segment_name(0))).unwrap();
    let mut reference = PrioritizedReplay::new(cfg(1000), D, A).unwrap();
    let m = Metrics::new();
    let mut p = Persist::start(dir.path(), persist, &cfg(1000), meta(), None, &m).unwrap();
    feed(&mut reference, &mut p, 3);
    writer_until(&p, |s| s.write_failures >= 1 && s.not_persisted == 21);
    // Past the pause, the next batches go to a new segment.
    std::thread::sleep(RETRY_AFTER);
    feed(&mut reference, &mut p, 2);
    let stats = p.close(reference.priority_state());
    let back = recover(dir.path(), &cfg(1000), &meta()).unwrap().unwrap();
    (stats, back, reference)
}

#[test]
fn a_failing_disk_loses_only_what_it_refused_and_writing_starts_again() {
    // The first flush meets the full disk; batches 1 and 2 come during the pause.
    let (stats, back, reference) = on_a_full_first_segment(&persist_cfg());
    assert_eq!(
        (stats.persisted, stats.not_persisted),
        (14, 21),
        "{stats:?}"
    );
    let r = &back.report;
    assert_eq!((r.rows_restored, r.damaged.len()), (14, 1), "{r:?}");
    assert!(r.damaged[0].contains("not a regular file"), "{r:?}");
    same_keys_as(&back.replay, &reference);
}

#[test]
fn a_segment_whose_finish_fails_at_rotation_counts_its_rows_as_not_persisted() {
    // No flush before the segment is full: batches 0 and 1 meet the full disk at the
    // rotation's `finish`, which batch 2 starts, not at a flush.
    let persist = PersistConfig {
        segment_rows: 14,
        flush_every_s: 600.0,
        ..persist_cfg()
    };
    let (stats, back, _) = on_a_full_first_segment(&persist);
    assert_eq!(
        (stats.persisted, stats.not_persisted),
        (14, 21),
        "every row taken is persisted or counted: {stats:?}"
    );
    assert_eq!(back.report.rows_restored, 14, "{:?}", back.report);
}

#[test]
fn a_stalled_disk_holds_at_most_queue_s_of_batches_and_counts_the_rest() {
    let dir = tempfile::tempdir().unwrap();
    // Opening a FIFO for writing waits for a reader: the writer stalls at the first segment,
    // as on a disk that stopped answering.
    let fifo = dir.path().join(segment_name(0));
    let made = std::process::Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .unwrap();
    assert!(made.success());
    let cfg_ = PersistConfig {
        queue_s: 0.2,
        ..persist_cfg()
    };
    let mut reference = PrioritizedReplay::new(cfg(1000), D, A).unwrap();
    let m = Metrics::new();
    let mut p = Persist::start(dir.path(), &cfg_, &cfg(1000), meta(), None, &m).unwrap();
    feed(&mut reference, &mut p, 2);
    std::thread::sleep(Duration::from_millis(300));
    // Past queue_s the queue takes nothing more, though it holds far less than queue_bytes.
    feed(&mut reference, &mut p, 2);
    let while_stalled = p.stats();
    let queue_seconds = m.render();
    // The disk answers again (read before asserting: a failed assertion would leave the
    // writer stalled and the test hanging in its drop).
    let reader = std::thread::spawn(move || std::fs::read(&fifo).map(|b| b.len()));
    assert_eq!(while_stalled.not_persisted, 14, "{while_stalled:?}");
    let waited = apex_telemetry::scrape_value(&queue_seconds, "apex_replay_persist_queue_seconds");
    assert!(waited.is_some_and(|w| w >= 0.3), "{queue_seconds}");
    // Once the writer has taken the queue, batches are queued again.
    writer_until(&p, |s| s.persisted + s.not_persisted >= 28);
    std::thread::sleep(RETRY_AFTER);
    feed(&mut reference, &mut p, 2);
    let stats = p.close(reference.priority_state());
    reader.join().unwrap().unwrap();
    assert_eq!(
        stats.persisted + stats.not_persisted,
        42,
        "every row taken is persisted or counted: {stats:?}"
    );
    assert!(
        stats.persisted >= 14,
        "the batches after the stall: {stats:?}"
    );
}
