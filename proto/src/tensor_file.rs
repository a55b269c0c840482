//! Versioned files of named F32 tensors, the container of apex's on-disk state besides the
//! networks (replay snapshots, optimiser moments): a `safetensors` file whose metadata holds
//! `format` and `version`, plus whatever keys the owner documents. Reading checks both, that every
//! tensor is F32 and that every value is finite.

use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use std::collections::HashMap;
use std::path::Path;
use std::str::FromStr;

#[derive(Debug, thiserror::Error)]
pub enum FileError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {reason}")]
    Invalid { path: String, reason: String },
}

/// A tensor to write: name, shape, row-major values.
pub type Named<'a> = (String, Vec<usize>, &'a [f32]);

fn invalid(path: &Path, reason: impl ToString) -> FileError {
    FileError::Invalid {
        path: path.display().to_string(),
        reason: reason.to_string(),
    }
}

// The file is little-endian; the in-memory f32s are written and read as they are.
const _: () = assert!(cfg!(target_endian = "little"));

/// Writes `tensors` with `format`, `version` and `meta` as metadata, whole or not at all.
/// The tensors' own buffers are streamed to the file: no copy of the data is made.
pub fn save(
    path: &Path,
    format: &str,
    version: &str,
    meta: &[(String, String)],
    tensors: &[Named<'_>],
) -> Result<(), FileError> {
    let views = tensors
        .iter()
        .map(|(name, shape, data)| {
            TensorView::new(Dtype::F32, shape.clone(), bytemuck::cast_slice(data))
                .map(|v| (name.as_str(), v))
                .map_err(|e| invalid(path, e))
        })
        .collect::<Result<Vec<_>, _>>()?;
    let mut header = HashMap::from([
        ("format".to_string(), format.to_string()),
        ("version".to_string(), version.to_string()),
    ]);
    header.extend(meta.iter().cloned());
    let header = Some(header);
    crate::write_atomic_with(path, |tmp| {
        safetensors::serialize_to_file(views, header, tmp).map_err(std::io::Error::other)
    })
    .map_err(|source| FileError::Io {
        path: path.display().to_string(),
        source,
    })
}

/// A file read by [`load`].
pub struct Loaded {
    path: String,
    pub meta: HashMap<String, String>,
    tensors: HashMap<String, (Vec<usize>, Vec<f32>)>,
}

/// Reads a file written by [`save`] with this `format` and `version`.
pub fn load(path: &Path, format: &str, version: &str) -> Result<Loaded, FileError> {
    let buf = std::fs::read(path).map_err(|source| FileError::Io {
        path: path.display().to_string(),
        source,
    })?;
    let (_, header) = SafeTensors::read_metadata(&buf).map_err(|e| invalid(path, e))?;
    let meta = header.metadata().clone().unwrap_or_default();
    if meta.get("format").map(String::as_str) != Some(format)
        || meta.get("version").map(String::as_str) != Some(version)
    {
        return Err(invalid(path, format!("not an {format} v{version} file")));
    }
    let st = SafeTensors::deserialize(&buf).map_err(|e| invalid(path, e))?;
    let mut tensors = HashMap::new();
    for (name, view) in st.tensors() {
        if view.dtype() != Dtype::F32 {
            return Err(invalid(
                path,
                format!("{name} is {:?}, not F32", view.dtype()),
            ));
        }
        let data: Vec<f32> = bytemuck::pod_collect_to_vec(view.data());
        if data.iter().any(|x| !x.is_finite()) {
            return Err(invalid(path, format!("{name} holds non-finite values")));
        }
        tensors.insert(name, (view.shape().to_vec(), data));
    }
    Ok(Loaded {
        path: path.display().to_string(),
        meta,
        tensors,
    })
}

impl Loaded {
    /// An error about this file.
    pub fn invalid(&self, reason: impl ToString) -> FileError {
        FileError::Invalid {
            path: self.path.clone(),
            reason: reason.to_string(),
        }
    }

    /// Metadata `key`, parsed.
    pub fn meta<T: FromStr>(&self, key: &str) -> Result<T, FileError> {
        self.meta
            .get(key)
            .and_then(|v| v.parse().ok())
            .ok_or_else(|| self.invalid(format!("metadata `{key}` missing or malformed")))
    }

    /// Removes and returns tensor `name` as `(shape, values)`.
    pub fn take(&mut self, name: &str) -> Result<(Vec<usize>, Vec<f32>), FileError> {
        self.tensors
            .remove(name)
            .ok_or_else(|| self.invalid(format!("tensor `{name}` missing")))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_and_rejects_other_formats_and_garbage() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x.safetensors");
        let t = [("a".to_string(), vec![2, 2], &[1.0f32, 2.0, 3.0, 4.0][..])];
        save(&path, "fmt", "1", &[("n".into(), "7".into())], &t).unwrap();
        let mut f = load(&path, "fmt", "1").unwrap();
        assert_eq!(f.meta::<usize>("n").unwrap(), 7);
        assert_eq!(f.take("a").unwrap(), (vec![2, 2], vec![1.0, 2.0, 3.0, 4.0]));
        assert!(f.take("a").is_err() && f.meta::<usize>("m").is_err());
        assert!(load(&path, "fmt", "2").is_err() && load(&path, "other", "1").is_err());
        save(
            &path,
            "fmt",
            "1",
            &[],
            &[("a".into(), vec![1], &[f32::NAN][..])],
        )
        .unwrap();
        assert!(
            load(&path, "fmt", "1")
                .err()
                .unwrap()
                .to_string()
                .contains("non-finite")
        );
        std::fs::write(&path, b"garbage").unwrap();
        assert!(load(&path, "fmt", "1").is_err());
        assert!(load(&dir.path().join("missing"), "fmt", "1").is_err());
    }
}
