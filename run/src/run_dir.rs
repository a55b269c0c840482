//! Making a run directory: the resolved `config.toml` (its `mode` included, so `--resume`
//! continues the run the way it ran) and `spec.json`, the two files every process reads.

use crate::TrainConfig;
use apex_learner::{ConfigError, TrainError};
use apex_proto::RunSpec;
use std::path::{Path, PathBuf};
use std::time::Duration;

#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Train(#[from] TrainError),
    #[error(transparent)]
    Env(#[from] apex_envs::EnvError),
    #[error(transparent)]
    Transport(#[from] apex_transport::TransportError),
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error(
        "{0} holds a checkpoint already: continue it with `apex train --resume {0}`, or use another --run-dir"
    )]
    Exists(String),
    #[error("the run has {0} env steps already; pass --steps beyond that to extend it")]
    Done(u64),
    #[error(
        "the run has used {0:.0} s of its time limit already; pass a longer --time to extend it"
    )]
    OutOfTime(f64),
    /// A process of a distributed run failed; `log` is the end of its log.
    #[error("{what}:\n{log}")]
    Process { what: String, log: String },
}

pub(crate) fn io(path: &Path) -> impl FnOnce(std::io::Error) -> RunError + '_ {
    move |source| RunError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// Validates `cfg` against its env, fills in the env's defaults and writes the run's files
/// into `run_dir` (created; a directory with a checkpoint is refused). Returns the env spec.
pub fn create(cfg: &mut TrainConfig, run_dir: &Path) -> Result<RunSpec, RunError> {
    cfg.validate()?;
    let env = apex_envs::make(&cfg.learner.env_id)?;
    cfg.apply_env_defaults(&*env);
    let spec = env.spec().clone();
    cfg.learner.validate_for(&spec)?;
    std::fs::create_dir_all(run_dir).map_err(io(run_dir))?;
    if apex_learner::checkpoint::find(run_dir).is_some() {
        return Err(RunError::Exists(run_dir.display().to_string()));
    }
    write_config(cfg, run_dir)?;
    let path = run_dir.join("spec.json");
    let json = serde_json::to_string_pretty(&spec).unwrap_or_default();
    apex_proto::write_atomic(&path, json).map_err(io(&path))?;
    Ok(spec)
}

/// Writes `cfg` as the run's `config.toml`.
pub fn write_config(cfg: &TrainConfig, run_dir: &Path) -> Result<(), RunError> {
    let path = run_dir.join("config.toml");
    apex_proto::write_atomic(&path, cfg.to_toml()).map_err(io(&path))
}

/// The run directory of a new run when none is given: `runs/<env>-<algo>-s<seed>-<unix time>`.
pub fn default_dir(cfg: &TrainConfig) -> PathBuf {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let l = &cfg.learner;
    PathBuf::from("runs").join(format!("{}-{}-s{}-{secs}", l.env_id, l.algo.name(), l.seed))
}

/// The config of the run in `run_dir` for `--resume`, with `total_steps` and `time_limit`
/// extended and written back, and the env steps its checkpoint has; refused when the run is
/// already that long.
pub fn resumable(
    run_dir: &Path,
    total_steps: Option<usize>,
    time_limit: Option<Duration>,
) -> Result<(TrainConfig, u64), RunError> {
    let checkpoint = apex_learner::checkpoint::find(run_dir)
        .ok_or_else(|| TrainError::NoCheckpoint(run_dir.display().to_string()))?;
    let mut cfg = TrainConfig::from_run_dir(run_dir)?;
    let state = apex_learner::checkpoint::read_state(&checkpoint).map_err(TrainError::from)?;
    if let Some(steps) = total_steps {
        cfg.learner.total_steps = steps;
    }
    if time_limit.is_some() {
        cfg.learner.time_limit = time_limit;
    }
    cfg.validate()?;
    if state.env_steps >= cfg.learner.total_steps as u64 {
        return Err(RunError::Done(state.env_steps));
    }
    if (cfg.learner.time_limit).is_some_and(|t| state.wall_s >= t.as_secs_f64()) {
        return Err(RunError::OutOfTime(state.wall_s));
    }
    write_config(&cfg, run_dir)?;
    Ok((cfg, state.env_steps))
}
