//! The files every process of a run reads from its run directory: `config.toml` (the resolved
//! run config, written by whoever starts the run) and `spec.json` (the env's [`RunSpec`]).
//! Each process takes only its own sections of the config, so the replay server and the
//! actors do not need to know the learner's hyper-parameters (nor link its libraries); the
//! learner and the launcher validate the whole file.

use crate::RunSpec;
use crate::wire::RunInfo;
use serde::de::DeserializeOwned;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum RunDirError {
    #[error("{path}: {source} (start the run with `apex train`, which writes it)")]
    Missing {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {reason}")]
    Invalid { path: String, reason: String },
}

pub struct RunDir {
    pub path: PathBuf,
    pub config: toml::Table,
    pub spec: RunSpec,
}

impl RunDir {
    pub fn open(path: &Path) -> Result<Self, RunDirError> {
        let read = |name: &str| {
            let p = path.join(name);
            std::fs::read_to_string(&p)
                .map(|text| (p.display().to_string(), text))
                .map_err(|source| RunDirError::Missing {
                    path: p.display().to_string(),
                    source,
                })
        };
        let (_, config) = read("config.toml")?;
        let (_, spec) = read("spec.json")?;
        Self::from_texts(path, &config, &spec)
    }

    /// A run directory from its two files' texts (an actor on another host gets them from
    /// the run's replay); `path` names where they came from in errors.
    pub fn from_texts(path: &Path, config: &str, spec: &str) -> Result<Self, RunDirError> {
        let invalid = |name: &str, e: &dyn std::fmt::Display| RunDirError::Invalid {
            path: path.join(name).display().to_string(),
            reason: e.to_string(),
        };
        let config = config
            .parse::<toml::Table>()
            .map_err(|e| invalid("config.toml", &e))?;
        let spec: RunSpec = serde_json::from_str(spec).map_err(|e| invalid("spec.json", &e))?;
        spec.validate().map_err(|e| invalid("spec.json", &e))?;
        Ok(Self {
            path: path.to_path_buf(),
            config,
            spec,
        })
    }

    /// The run as a remote actor's join answer carries it.
    pub fn info(&self) -> RunInfo {
        RunInfo {
            spec_json: serde_json::to_string(&self.spec).unwrap_or_default(),
            config_toml: toml::to_string(&self.config).unwrap_or_default(),
        }
    }

    /// The `[name]` section as `T` (its defaults where absent); unknown keys are errors.
    pub fn section<T: DeserializeOwned + Default>(&self, name: &str) -> Result<T, RunDirError> {
        match self.config.get(name) {
            None => Ok(T::default()),
            Some(v) => v.clone().try_into().map_err(|e| RunDirError::Invalid {
                path: self.path.join("config.toml").display().to_string(),
                reason: format!("[{name}]: {e}"),
            }),
        }
    }

    /// The top-level keys (and sections) that `T` names, as `T`; other keys are left to the
    /// roles that read them.
    pub fn top_level<T: DeserializeOwned>(&self) -> Result<T, RunDirError> {
        self.config
            .clone()
            .try_into()
            .map_err(|e| RunDirError::Invalid {
                path: self.path.join("config.toml").display().to_string(),
                reason: e.to_string(),
            })
    }

    /// A top-level integer key (e.g. `seed`), or `default` where absent.
    pub fn integer(&self, key: &str, default: u64) -> Result<u64, RunDirError> {
        match self.config.get(key) {
            None => Ok(default),
            Some(toml::Value::Integer(i)) if *i >= 0 => Ok(*i as u64),
            Some(v) => Err(RunDirError::Invalid {
                path: self.path.join("config.toml").display().to_string(),
                reason: format!("{key} = {v} is not a non-negative integer"),
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::BoxSpace;
    use serde::Deserialize;

    #[derive(Debug, Default, Deserialize, PartialEq)]
    #[serde(default, deny_unknown_fields)]
    struct Part {
        a: u32,
        b: String,
    }

    #[test]
    fn reads_sections_and_names_what_is_wrong() {
        let dir = tempfile::tempdir().unwrap();
        let err = RunDir::open(dir.path()).err().unwrap();
        assert!(err.to_string().contains("config.toml"), "{err}");
        std::fs::write(
            dir.path().join("config.toml"),
            "seed = 3\n[part]\na = 2\n[bad]\nzzz = 1\n",
        )
        .unwrap();
        let spec = RunSpec {
            env_id: "Pendulum-v1".into(),
            observation_space: BoxSpace::uniform(3, -8.0, 8.0),
            action_space: BoxSpace::uniform(1, -2.0, 2.0),
            max_episode_steps: 200,
            aux_target_dims: None,
        };
        std::fs::write(
            dir.path().join("spec.json"),
            serde_json::to_string(&spec).unwrap(),
        )
        .unwrap();
        let run = RunDir::open(dir.path()).unwrap();
        assert_eq!(run.spec, spec);
        assert_eq!(run.integer("seed", 0).unwrap(), 3);
        #[derive(Debug, Default, Deserialize)]
        #[serde(default)]
        struct Top {
            seed: u64,
        }
        assert_eq!(run.top_level::<Top>().unwrap().seed, 3);
        assert_eq!(
            run.section::<Part>("part").unwrap(),
            Part {
                a: 2,
                b: String::new()
            }
        );
        assert_eq!(run.section::<Part>("absent").unwrap(), Part::default());
        let err = run.section::<Part>("bad").unwrap_err();
        assert!(
            err.to_string().contains("[bad]") && err.to_string().contains("zzz"),
            "{err}"
        );
    }
}
