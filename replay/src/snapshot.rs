//! On-disk snapshot of a [`ReplayBuffer`], so a resumed run trains on the data it had.
//!
//! Format: one `safetensors` file with five F32 tensors in storage order — `obs` and `next_obs`
//! `[len, obs_dim]`, `action` `[len, act_dim]`, `reward` and `done` `[len]` — and metadata
//! `format = "apex-replay-uniform"`, `version = "1"`, `capacity`, `head` (the slot the next
//! push overwrites).

use crate::ReplayBuffer;
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use std::collections::HashMap;
use std::path::Path;

const FORMAT: &str = "apex-replay-uniform";
const VERSION: &str = "1";

#[derive(Debug, thiserror::Error)]
pub enum SnapshotError {
    #[error("replay snapshot {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("replay snapshot {path}: {reason}")]
    Invalid { path: String, reason: String },
}

fn bytes(x: &[f32]) -> Vec<u8> {
    x.iter().flat_map(|v| v.to_le_bytes()).collect()
}

impl ReplayBuffer {
    pub fn save(&self, path: &Path) -> Result<(), SnapshotError> {
        let invalid = |reason: String| SnapshotError::Invalid {
            path: path.display().to_string(),
            reason,
        };
        let (n, d, a) = (self.len, self.obs_dim, self.act_dim);
        let cols: [(&str, Vec<u8>, Vec<usize>); 5] = [
            ("obs", bytes(&self.obs), vec![n, d]),
            ("action", bytes(&self.action), vec![n, a]),
            ("reward", bytes(&self.reward), vec![n]),
            ("next_obs", bytes(&self.next_obs), vec![n, d]),
            ("done", bytes(&self.done), vec![n]),
        ];
        let views = cols
            .iter()
            .map(|(name, data, shape)| {
                TensorView::new(Dtype::F32, shape.clone(), data)
                    .map(|v| (*name, v))
                    .map_err(|e| invalid(e.to_string()))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let meta = HashMap::from([
            ("format".to_string(), FORMAT.to_string()),
            ("version".to_string(), VERSION.to_string()),
            ("capacity".to_string(), self.capacity.to_string()),
            ("head".to_string(), self.head.to_string()),
        ]);
        let buf = safetensors::serialize(views, Some(meta)).map_err(|e| invalid(e.to_string()))?;
        std::fs::write(path, buf).map_err(|source| SnapshotError::Io {
            path: path.display().to_string(),
            source,
        })
    }

    /// Loads a snapshot written by [`ReplayBuffer::save`] for the given dims; anything else in
    /// the file (other dims, a foreign format, non-finite values) is an error.
    pub fn load(path: &Path, obs_dim: usize, act_dim: usize) -> Result<Self, SnapshotError> {
        let invalid = |reason: String| SnapshotError::Invalid {
            path: path.display().to_string(),
            reason,
        };
        let buf = std::fs::read(path).map_err(|source| SnapshotError::Io {
            path: path.display().to_string(),
            source,
        })?;
        let (_, header) = SafeTensors::read_metadata(&buf).map_err(|e| invalid(e.to_string()))?;
        let meta = header.metadata().clone().unwrap_or_default();
        if meta.get("format").map(String::as_str) != Some(FORMAT)
            || meta.get("version").map(String::as_str) != Some(VERSION)
        {
            return Err(invalid(format!("not an {FORMAT} v{VERSION} file")));
        }
        let number = |key: &str| -> Result<usize, SnapshotError> {
            meta.get(key)
                .and_then(|v| v.parse().ok())
                .ok_or_else(|| invalid(format!("metadata `{key}` missing or not a number")))
        };
        let (capacity, head) = (number("capacity")?, number("head")?);
        let st = SafeTensors::deserialize(&buf).map_err(|e| invalid(e.to_string()))?;
        let column = |name: &str, width: Option<usize>| -> Result<Vec<f32>, SnapshotError> {
            let t = st
                .tensor(name)
                .map_err(|e| invalid(format!("{name}: {e}")))?;
            let shape_ok = match width {
                Some(w) => t.shape().len() == 2 && t.shape()[1] == w,
                None => t.shape().len() == 1,
            };
            if t.dtype() != Dtype::F32 || !shape_ok {
                return Err(invalid(format!(
                    "{name}: {:?} {:?} does not match obs_dim {obs_dim}, act_dim {act_dim}",
                    t.dtype(),
                    t.shape()
                )));
            }
            let v: Vec<f32> = t
                .data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            if v.iter().any(|x| !x.is_finite()) {
                return Err(invalid(format!("{name} holds non-finite values")));
            }
            Ok(v)
        };
        let r = ReplayBuffer {
            obs: column("obs", Some(obs_dim))?,
            action: column("action", Some(act_dim))?,
            reward: column("reward", None)?,
            next_obs: column("next_obs", Some(obs_dim))?,
            done: column("done", None)?,
            len: 0,
            capacity,
            obs_dim,
            act_dim,
            head,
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
            return Err(invalid(format!(
                "inconsistent columns: {len} rows, capacity {capacity}, head {head}"
            )));
        }
        Ok(ReplayBuffer { len, ..r })
    }
}

#[cfg(test)]
mod tests {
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
            r.push(&[x, -x], &[x], x, &[x, x], i == 3).unwrap();
        }
        r.save(&path).unwrap();
        let mut back = ReplayBuffer::load(&path, 2, 1).unwrap();
        assert_eq!((back.len(), back.capacity(), back.head), (5, 5, 2));
        assert_eq!(back.reward, r.reward);
        // The next push must evict the oldest (2.0), as the original would.
        back.push(&[9.0, 9.0], &[9.0], 9.0, &[9.0, 9.0], false)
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
        r.push(&[0.0, 0.0], &[0.0], 0.0, &[0.0, 0.0], false)
            .unwrap();
        r.save(&path).unwrap();
        let err = ReplayBuffer::load(&path, 3, 1).err().unwrap();
        assert!(err.to_string().contains("obs"), "{err}");
        std::fs::write(&path, b"not a safetensors file").unwrap();
        assert!(ReplayBuffer::load(&path, 2, 1).is_err());
        assert!(ReplayBuffer::load(&dir.path().join("missing"), 2, 1).is_err());
    }
}
