//! On-disk snapshots of both replays, so a resumed run trains on the data it had.
//!
//! Format (an `apex_proto::tensor_file`): F32 tensors in storage order — `obs` and `next_obs`
//! `[len, obs_dim]`, `action` `[len, act_dim]`, `reward` and `done` `[len]` — and metadata
//! `capacity`, `head` (the slot the next push overwrites).
//!
//! - [`ReplayBuffer`]: `format = "apex-replay-uniform"`, `version = "1"`.
//! - [`PrioritizedReplay`]: `format = "apex-replay-prioritized"`, `version = "1"`, plus the
//!   tensor `priority` `[len]` (each slot's `p^α`) and metadata `inserted` (the next key),
//!   `max_priority`, `sampled_batches` (β's annealing clock) and the config's `alpha`, `eps`
//!   (a snapshot loads only under the α it was written with).

use crate::prioritized::PrioritizedReplay;
use crate::storage::Storage;
use crate::{Batch, ReplayBuffer};
use apex_proto::tensor_file::{self, FileError, Loaded};
use std::path::Path;

const UNIFORM: &str = "apex-replay-uniform";
const PRIORITIZED: &str = "apex-replay-prioritized";
const VERSION: &str = "1";

/// Writes `storage`'s rows with `meta` and `extra` tensors beside them.
fn save_storage(
    path: &Path,
    format: &str,
    storage: &Storage,
    meta: &[(String, String)],
    extra: &[(String, Vec<usize>, &[f32])],
) -> Result<(), FileError> {
    let s = storage;
    let (n, d, a) = (s.len, s.obs_dim, s.act_dim);
    let mut all_meta = vec![
        ("capacity".to_string(), s.capacity.to_string()),
        ("head".to_string(), s.head.to_string()),
    ];
    all_meta.extend_from_slice(meta);
    let c = s.columns();
    let mut columns = vec![
        ("obs".to_string(), vec![n, d], &c.obs[..]),
        ("action".to_string(), vec![n, a], &c.action[..]),
        ("reward".to_string(), vec![n], &c.reward[..]),
        ("next_obs".to_string(), vec![n, d], &c.next_obs[..]),
        ("done".to_string(), vec![n], &c.done[..]),
    ];
    columns.extend(extra.iter().map(|(k, s, v)| (k.clone(), s.clone(), *v)));
    tensor_file::save(path, format, VERSION, &all_meta, &columns)
}

/// Reads the rows of a snapshot for the given dims; the file stays open for the rest.
fn load_storage(
    path: &Path,
    format: &str,
    obs_dim: usize,
    act_dim: usize,
) -> Result<(Storage, Loaded), FileError> {
    let mut f = tensor_file::load(path, format, VERSION)?;
    let (capacity, head): (usize, usize) = (f.meta("capacity")?, f.meta("head")?);
    let mut column = |name: &str, width: Option<usize>| -> Result<Vec<f32>, FileError> {
        let (shape, data) = f.take(name)?;
        let fits = match width {
            Some(w) => shape.len() == 2 && shape[1] == w,
            None => shape.len() == 1,
        };
        if !fits {
            return Err(f.invalid(format!(
                "{name} has shape {shape:?}, which does not fit obs_dim {obs_dim}, act_dim {act_dim}"
            )));
        }
        Ok(data)
    };
    let r = Batch {
        obs: column("obs", Some(obs_dim))?,
        action: column("action", Some(act_dim))?,
        reward: column("reward", None)?,
        next_obs: column("next_obs", Some(obs_dim))?,
        done: column("done", None)?,
        n: 0,
    };
    let len = r.reward.len();
    let consistent = r.obs.len() == len * obs_dim
        && r.next_obs.len() == len * obs_dim
        && r.action.len() == len * act_dim
        && r.done.len() == len
        && len <= capacity
        && capacity > 0
        && head < capacity
        && (len == capacity || head == len);
    if !consistent {
        return Err(f.invalid(format!(
            "inconsistent columns: {len} rows, capacity {capacity}, head {head}"
        )));
    }
    let storage = Storage::from_columns(capacity, obs_dim, act_dim, &r, head)
        .map_err(|e| f.invalid(e.to_string()))?;
    Ok((storage, f))
}

impl ReplayBuffer {
    pub fn save(&self, path: &Path) -> Result<(), FileError> {
        save_storage(path, UNIFORM, &self.storage, &[], &[])
    }

    /// Loads a snapshot written by [`ReplayBuffer::save`] for the given dims; anything else in
    /// the file (other dims, a foreign format, non-finite values) is an error.
    pub fn load(path: &Path, obs_dim: usize, act_dim: usize) -> Result<Self, FileError> {
        let (storage, _) = load_storage(path, UNIFORM, obs_dim, act_dim)?;
        Ok(ReplayBuffer { storage })
    }
}

impl PrioritizedReplay {
    pub fn save(&self, path: &Path) -> Result<(), FileError> {
        let meta = [
            ("inserted".to_string(), self.inserted.to_string()),
            ("max_priority".to_string(), self.max_priority.to_string()),
            (
                "sampled_batches".to_string(),
                self.sampled_batches.to_string(),
            ),
            ("alpha".to_string(), self.cfg.alpha.to_string()),
            ("eps".to_string(), self.cfg.eps.to_string()),
        ];
        let n = self.storage.len;
        let priorities: Vec<f32> = (0..n).map(|i| self.tree.get(i) as f32).collect();
        let extra = [("priority".to_string(), vec![n], &priorities[..])];
        save_storage(path, PRIORITIZED, &self.storage, &meta, &extra)
    }

    /// Loads a snapshot written by [`PrioritizedReplay::save`] into a replay made from `cfg`
    /// (its capacity and α must be the snapshot's; β and its schedule may change).
    pub fn load(
        path: &Path,
        cfg: crate::PrioritizedConfig,
        obs_dim: usize,
        act_dim: usize,
    ) -> Result<Self, FileError> {
        let (storage, mut f) = load_storage(path, PRIORITIZED, obs_dim, act_dim)?;
        let (alpha, eps): (f64, f64) = (f.meta("alpha")?, f.meta("eps")?);
        if storage.capacity != cfg.capacity || alpha != cfg.alpha || eps != cfg.eps {
            return Err(f.invalid(format!(
                "written with capacity {}, alpha {alpha}, eps {eps}; the config says {}, {}, {}",
                storage.capacity, cfg.capacity, cfg.alpha, cfg.eps
            )));
        }
        let (shape, priorities) = f.take("priority")?;
        if shape != [storage.len] || priorities.iter().any(|&p| p < 0.0) {
            return Err(f.invalid(format!("priority has shape {shape:?} or negative values")));
        }
        let inserted: u64 = f.meta("inserted")?;
        let max_priority: f64 = f.meta("max_priority")?;
        let sampled_batches: u64 = f.meta("sampled_batches")?;
        // The next key's slot must be the ring's head, or keys would name the wrong rows.
        if inserted % storage.capacity as u64 != storage.head as u64
            || inserted < storage.len as u64
        {
            return Err(f.invalid(format!(
                "inserted {inserted} does not match head {} of capacity {}",
                storage.head, storage.capacity
            )));
        }
        let mut r = PrioritizedReplay::new(cfg, storage.obs_dim, storage.act_dim)
            .map_err(|e| f.invalid(e.to_string()))?;
        r.tree.set_range(0, priorities.iter().map(|&p| p as f64));
        r.storage = storage;
        r.inserted = inserted;
        r.max_priority = max_priority;
        r.sampled_batches = sampled_batches;
        Ok(r)
    }
}

#[cfg(test)]
mod tests {
    use crate::storage::row;
    use crate::{Batch, PrioritizedBatch, PrioritizedConfig, PrioritizedReplay, ReplayBuffer};
    use rand::SeedableRng;
    use rand::rngs::StdRng;

    #[test]
    fn round_trips_and_keeps_fifo_order() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("replay.safetensors");
        let mut r = ReplayBuffer::new(5, 2, 1).unwrap();
        for i in 0..7 {
            let x = i as f32;
            r.insert_batch(&row(&[x, -x], &[x], &[x], &[x, x], i == 3))
                .unwrap();
        }
        r.save(&path).unwrap();
        let mut back = ReplayBuffer::load(&path, 2, 1).unwrap();
        assert_eq!((back.len(), back.capacity(), back.storage.head), (5, 5, 2));
        assert_eq!(back.storage.columns(), r.storage.columns());
        // The next push must evict the oldest (2.0), as the original would.
        back.insert_batch(&row(&[9.0, 9.0], &[9.0], &[9.0], &[9.0, 9.0], false))
            .unwrap();
        let mut b = Batch::default();
        back.sample(500, &mut StdRng::seed_from_u64(0), &mut b)
            .unwrap();
        assert!(!b.reward.contains(&2.0) && b.reward.contains(&9.0));
    }

    #[test]
    fn wrong_dims_and_garbage_are_errors() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("replay.safetensors");
        let mut r = ReplayBuffer::new(3, 2, 1).unwrap();
        r.insert_batch(&row(&[0.0, 0.0], &[0.0], &[0.0], &[0.0, 0.0], false))
            .unwrap();
        r.save(&path).unwrap();
        let err = ReplayBuffer::load(&path, 3, 1).err().unwrap();
        assert!(err.to_string().contains("obs"), "{err}");
        std::fs::write(&path, b"not a safetensors file").unwrap();
        assert!(ReplayBuffer::load(&path, 2, 1).is_err());
        assert!(ReplayBuffer::load(&dir.path().join("missing"), 2, 1).is_err());
    }

    #[test]
    fn prioritized_snapshots_keep_rows_priorities_and_keys() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("replay.safetensors");
        let cfg = PrioritizedConfig {
            capacity: 6,
            beta_anneal_batches: 10,
            ..PrioritizedConfig::default()
        };
        let mut r = PrioritizedReplay::new(cfg.clone(), 2, 1).unwrap();
        for i in 0..9 {
            let x = i as f32;
            r.insert_batch(
                &row(&[x, -x], &[x], &[x], &[x, x], i == 4),
                Some(&[1.0 + i as f32]),
            )
            .unwrap();
        }
        let mut out = PrioritizedBatch::default();
        r.sample(4, &mut StdRng::seed_from_u64(1), &mut out)
            .unwrap();
        r.save(&path).unwrap();
        let mut back = PrioritizedReplay::load(&path, cfg.clone(), 2, 1).unwrap();
        assert_eq!(
            (back.len(), back.inserted(), back.beta()),
            (r.len(), r.inserted(), r.beta())
        );
        // Same draws from the same seed: rows, keys and weights alike.
        let (mut a, mut b) = (PrioritizedBatch::default(), PrioritizedBatch::default());
        r.sample(16, &mut StdRng::seed_from_u64(2), &mut a).unwrap();
        back.sample(16, &mut StdRng::seed_from_u64(2), &mut b)
            .unwrap();
        assert_eq!(
            (a.keys.clone(), a.batch.clone()),
            (b.keys.clone(), b.batch.clone())
        );
        for (x, y) in a.weights.iter().zip(&b.weights) {
            assert!((x - y).abs() < 1e-5, "{x} vs {y}");
        }
        // Keys sampled before the save still update the right rows after the load.
        assert_eq!(
            back.update_priorities(&out.keys, &[3.0; 4])
                .unwrap()
                .applied,
            4
        );
        // Another capacity or alpha is refused, naming what differs.
        let other = PrioritizedConfig { alpha: 0.5, ..cfg };
        let err = PrioritizedReplay::load(&path, other, 2, 1).err().unwrap();
        assert!(err.to_string().contains("alpha"), "{err}");
    }
}
