//! On-disk snapshot of the single-process mode's uniform replay, so a resumed run trains on
//! the data it had (the replay server keeps its data in segments instead: `segments.rs`).
//!
//! Format (an `apex_proto::tensor_file`): F32 tensors in storage order — `obs` and `next_obs`
//! `[len, obs_dim]`, `action` `[len, act_dim]`, `reward` and `done` `[len]` — and metadata
//! `capacity`, `head` (the slot the next push overwrites).
//! `format = "apex-replay-uniform"`, `version = "1"`.

use crate::storage::Storage;
use crate::{Batch, ReplayBuffer};
use apex_proto::tensor_file::{self, FileError};
use std::path::Path;

const UNIFORM: &str = "apex-replay-uniform";
const VERSION: &str = "1";

/// Writes `storage`'s rows.
fn save_storage(path: &Path, storage: &Storage) -> Result<(), FileError> {
    let s = storage;
    let (n, d, a) = (s.len, s.obs_dim, s.act_dim);
    let meta = [
        ("capacity".to_string(), s.capacity.to_string()),
        ("head".to_string(), s.head.to_string()),
    ];
    let c = s.columns();
    let columns = [
        ("obs".to_string(), vec![n, d], &c.obs[..]),
        ("action".to_string(), vec![n, a], &c.action[..]),
        ("reward".to_string(), vec![n], &c.reward[..]),
        ("next_obs".to_string(), vec![n, d], &c.next_obs[..]),
        ("done".to_string(), vec![n], &c.done[..]),
    ];
    tensor_file::save(path, UNIFORM, VERSION, &meta, &columns)
}

/// Reads the rows of a snapshot for the given dims.
fn load_storage(path: &Path, obs_dim: usize, act_dim: usize) -> Result<Storage, FileError> {
    let mut f = tensor_file::load(path, UNIFORM, VERSION)?;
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
    Storage::from_columns(capacity, obs_dim, act_dim, &r, head)
        .map_err(|e| f.invalid(e.to_string()))
}

impl ReplayBuffer {
    pub fn save(&self, path: &Path) -> Result<(), FileError> {
        save_storage(path, &self.storage)
    }

    /// Loads a snapshot written by [`ReplayBuffer::save`] for the given dims; anything else in
    /// the file (other dims, a foreign format, non-finite values) is an error.
    pub fn load(path: &Path, obs_dim: usize, act_dim: usize) -> Result<Self, FileError> {
        let storage = load_storage(path, obs_dim, act_dim)?;
        Ok(ReplayBuffer { storage })
    }
}

#[cfg(test)]
mod tests {
    use crate::storage::row;
    use crate::{Batch, ReplayBuffer};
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
}
