//! The replay's segments read outside apex: the README's Python snippet (Python's `mcap` reader
//! and NumPy, from the tests' venv) gets back every value the replay wrote, also from a segment a
//! crash cut short (up to its last whole chunk, as apex reads it).

use apex_proto::TransitionBuf;
use apex_replay::segments::{self, Persist, PersistConfig, SegmentMeta};
use apex_replay::{PrioritizedConfig, PrioritizedReplay};
use apex_telemetry::Metrics;
use apex_tests::python;
use std::path::Path;
use std::process::Command;

/// The README's block after its `segments-snippet` marker.
fn snippet() -> String {
    let readme =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../README.md"))
            .expect("README.md");
    let after = readme
        .split("<!-- segments-snippet")
        .nth(1)
        .expect("the README's segments snippet");
    let code = after.split("```python\n").nth(1).expect("its python block");
    code.split("\n```").next().unwrap().to_string()
}

#[test]
fn the_readmes_python_reader_gets_back_every_value_the_replay_wrote() {
    let dir = tempfile::tempdir().unwrap();
    let (d, a) = (4, 2);
    let meta = SegmentMeta {
        obs_dim: d,
        act_dim: a,
        env: "Test-v0".into(),
        spec_hash: 42,
    };
    let cfg = PrioritizedConfig::default();
    // Many chunks: a flush after each batch.
    let persist = PersistConfig {
        segment_rows: 50,
        flush_every_s: 0.01,
        ..PersistConfig::default()
    };
    let seg_dir = dir.path().join(segments::DIR);
    let metrics = Metrics::new();
    let mut p = Persist::start(&seg_dir, &persist, &cfg, meta.clone(), None, &metrics).unwrap();
    let mut replay = PrioritizedReplay::new(cfg, d, a).unwrap();
    // Values whose bits matter: tiny, huge, negative zero, irrational.
    let x = |i: usize| ((i as f32) * 0.7311).sin() * 10f32.powi((i % 9) as i32 - 4);
    for b in 0..9usize {
        let n = 13;
        let col = |w: usize, k: usize| {
            (0..n * w)
                .map(|j| x(b * 1000 + k * 100 + j))
                .collect::<Vec<_>>()
        };
        let (obs, action, reward, next_obs) = (col(d, 0), col(a, 1), col(1, 2), col(d, 3));
        let terminated: Vec<u8> = (0..n).map(|j| (j % 4 == 0) as u8).collect();
        let truncated: Vec<u8> = (0..n).map(|j| (j % 6 == 1) as u8).collect();
        let buf = TransitionBuf::from_columns(obs, action, reward, next_obs, terminated, truncated);
        let rows = buf.rows();
        let priority: Vec<f32> = (0..n).map(|j| j as f32).collect();
        let priority = b.is_multiple_of(2).then_some(&priority[..]);
        let key = replay.insert_batch(&rows, priority).unwrap();
        let batch = apex_proto::wire::TransitionBatch {
            actor: b as u32 % 3,
            stream: 5,
            seq: b as u64,
            rows,
            priority,
        };
        p.append(key, &batch);
        std::thread::sleep(std::time::Duration::from_millis(30));
    }
    p.close(replay.priority_state());

    // Closed segments, and the newest cut in half as a crash leaves it: both readers agree.
    let rows = same_in_python_and_apex(dir.path(), &meta);
    assert_eq!(rows, 9 * 13);
    let files = segments::list(&seg_dir).unwrap();
    let (_, last) = files.last().unwrap();
    let bytes = std::fs::read(last).unwrap();
    std::fs::write(last, &bytes[..bytes.len() / 2]).unwrap();
    let cut = same_in_python_and_apex(dir.path(), &meta);
    assert!(cut > 0 && cut < rows, "{cut} of {rows} rows before the cut");
}

/// Reads the segments of `run_dir` with the README's Python and with apex, asserts the two
/// agree bit for bit, and returns the rows.
fn same_in_python_and_apex(run_dir: &Path, meta: &SegmentMeta) -> usize {
    let script = format!(
        "{}\nimport json, sys\nr = read_replay(sys.argv[1])\nprint(json.dumps({{k: v.tolist() for k, v in r.items()}}))\n",
        snippet()
    );
    let out = Command::new(python())
        .arg("-c")
        .arg(&script)
        .arg(run_dir)
        .output()
        .expect("the tests' python (scripts/setup-mujoco --venv)");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let got: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let mut want: Vec<(&str, Vec<f64>)> = [
        "key",
        "obs",
        "action",
        "reward",
        "next_obs",
        "terminated",
        "truncated",
    ]
    .iter()
    .map(|k| (*k, Vec::new()))
    .collect();
    let files = segments::list(&run_dir.join(segments::DIR)).unwrap();
    assert!(files.len() >= 2, "{files:?}");
    for (_, path) in files {
        let (records, _) = segments::read(&path, meta).unwrap();
        for rec in &records {
            let r = rec.record();
            let keys = (0..r.len()).map(|i| (r.first_key + i as u64) as f64);
            let r = r.batch;
            want[0].1.extend(keys);
            for (i, col) in [r.rows.obs, r.rows.action, r.rows.reward, r.rows.next_obs]
                .iter()
                .enumerate()
            {
                want[i + 1].1.extend(col.iter().map(|&v| v as f64));
            }
            want[5]
                .1
                .extend(r.rows.terminated.iter().map(|&v| v as f64));
            want[6].1.extend(r.rows.truncated.iter().map(|&v| v as f64));
        }
    }
    let rows = want[0].1.len();
    for (name, values) in want {
        let flat: Vec<f64> = if rows == 0 {
            Vec::new()
        } else {
            flatten(&got[name])
        };
        assert_eq!(flat.len(), values.len(), "{name}");
        for (i, (g, w)) in flat.iter().zip(&values).enumerate() {
            // Every value is an f32: JSON's decimal text comes back to the same f32 bits.
            let (g, w) = (*g as f32, *w as f32);
            assert!(
                g.to_bits() == w.to_bits(),
                "{name}[{i}]: python {g}, apex {w}"
            );
        }
    }
    rows
}

fn flatten(v: &serde_json::Value) -> Vec<f64> {
    match v {
        serde_json::Value::Array(a) => a.iter().flat_map(flatten).collect(),
        serde_json::Value::Bool(b) => vec![*b as u8 as f64],
        v => vec![v.as_f64().expect("a number")],
    }
}
