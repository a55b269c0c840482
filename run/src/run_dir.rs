//! Making a run directory: the resolved `config.toml` (its `mode` included, so `--resume`
//! continues the run the way it ran) and `spec.json`, the two files every process reads.

use crate::TrainConfig;
use apex_learner::checkpoint::TrainState;
use apex_learner::{ConfigError, TrainError};
use apex_proto::{Mode, RunSpec};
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
    #[error(transparent)]
    RunDir(#[from] apex_proto::run_dir::RunDirError),
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error(
        "{0} holds an earlier run ({1}): continue it with `apex train --resume {0}`, or use another --run-dir"
    )]
    Exists(String, &'static str),
    #[error("the run has {0} env steps already; pass --steps beyond that to extend it")]
    Done(u64),
    #[error(
        "the run has used {0:.0} s of its time limit already; pass a longer --time to extend it"
    )]
    OutOfTime(f64),
    #[error(
        "the single-process mode builds its env here, so it needs one whose spec is known here"
    )]
    NoSpec,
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
/// into `run_dir` (created; a directory with a checkpoint or replay segments is refused).
/// Returns the env spec; `None` for a run whose env is served on other hosts only (`ext:NAME`
/// with no local actors, listening for remote ones), whose replay takes the spec from its
/// first actor and writes `spec.json` then.
pub fn create(cfg: &mut TrainConfig, run_dir: &Path) -> Result<Option<RunSpec>, RunError> {
    cfg.validate()?;
    let spec = env_spec(cfg)?;
    if let Some(spec) = &spec {
        cfg.learner.validate_for(spec)?;
    }
    std::fs::create_dir_all(run_dir).map_err(io(run_dir))?;
    if let Some(what) = earlier_run(run_dir) {
        return Err(RunError::Exists(run_dir.display().to_string(), what));
    }
    write_config(cfg, run_dir)?;
    if let Some(spec) = &spec {
        let path = run_dir.join("spec.json");
        let json = serde_json::to_string_pretty(spec).unwrap_or_default();
        apex_proto::write_atomic(&path, json).map_err(io(&path))?;
    }
    Ok(spec)
}

/// Whether the run's env is served on other hosts only: its spec comes with the first actor.
pub fn spec_from_first_actor(cfg: &TrainConfig) -> bool {
    apex_actor::ext_env::served_name(&cfg.learner.env_id).is_some()
        && cfg.actors.count == 0
        && !cfg.transport.listen.is_empty()
}

/// The spec of the run's env, with the env's defaults applied to `cfg`: a built-in env is
/// built here; an `ext:NAME` env is asked by one of its servers on this host (waited for, and
/// said), and with `actors.count = 0` the run gets one actor per server found; `None` when
/// its servers are on other hosts only ([`spec_from_first_actor`]).
fn env_spec(cfg: &mut TrainConfig) -> Result<Option<RunSpec>, RunError> {
    let id = cfg.learner.env_id.clone();
    let Some(name) = apex_actor::ext_env::served_name(&id) else {
        let env = apex_envs::make(&id)?;
        cfg.apply_env_defaults(env.aux_target_dims());
        return Ok(Some(env.spec().clone()));
    };
    if spec_from_first_actor(cfg) {
        return Ok(None);
    }
    let stop = apex_process::stop_flag().map_err(io(Path::new("signal handlers")))?;
    let (served, servers) = apex_actor::ext_env::probe(name, &stop)?;
    cfg.apply_env_defaults(served.aux_target_dims.clone());
    if cfg.actors.count == 0 {
        cfg.actors.count = servers;
    }
    tracing::info!(env = %id, serves = %served.description, envs = served.num_envs, servers, actors = cfg.actors.count, "the env's spec, from its server");
    Ok(Some(served.run_spec(&id)))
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

/// What of an earlier run `run_dir` holds, if anything.
fn earlier_run(run_dir: &Path) -> Option<&'static str> {
    if apex_learner::checkpoint::find(run_dir).is_some() {
        Some("a checkpoint")
    } else if has_segments(run_dir) {
        Some("replay segments")
    } else {
        None
    }
}

fn has_segments(run_dir: &Path) -> bool {
    apex_replay::segments::exists(&run_dir.join(apex_replay::segments::DIR))
}

/// The config of the run in `run_dir` for `--resume`, with `total_steps` and `time_limit`
/// extended and written back, and the env steps its checkpoint has; refused when the run is
/// already that long. A distributed run killed before its first checkpoint resumes too, at
/// step 0, when its replay left segments: the learner starts afresh on the data they hold.
pub fn resumable(
    run_dir: &Path,
    total_steps: Option<usize>,
    time_limit: Option<Duration>,
) -> Result<(TrainConfig, u64), RunError> {
    let no_checkpoint = || TrainError::NoCheckpoint(run_dir.display().to_string());
    let checkpoint = apex_learner::checkpoint::newest_state(run_dir).map_err(TrainError::from)?;
    // Nothing of a run there (not even its config): say what `--resume` looks for.
    if checkpoint.is_none() && !has_segments(run_dir) {
        return Err(no_checkpoint().into());
    }
    let mut cfg = TrainConfig::from_run_dir(run_dir)?;
    let state = match checkpoint {
        Some(state) => state,
        None if cfg.mode == Mode::Apex => TrainState::default(),
        None => return Err(no_checkpoint().into()),
    };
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

#[cfg(test)]
mod tests {
    use super::*;

    fn pendulum(mode: Mode) -> TrainConfig {
        let mut cfg = TrainConfig::preset("Pendulum-v1").unwrap();
        cfg.mode = mode;
        cfg
    }

    /// A segment as a killed replay leaves it (only its name counts here).
    fn leave_segment(run: &Path) {
        let dir = run.join(apex_replay::segments::DIR);
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("segment-00000000000000000000.mcap"), b"").unwrap();
    }

    #[test]
    fn a_distributed_run_killed_before_its_first_checkpoint_resumes_from_its_segments() {
        let dir = tempfile::tempdir().unwrap();
        let run = dir.path().join("run");
        create(&mut pendulum(Mode::Apex), &run).unwrap();
        // Nothing written by any process yet: nothing to resume.
        let err = resumable(&run, None, None).unwrap_err();
        assert!(
            matches!(err, RunError::Train(TrainError::NoCheckpoint(_))),
            "{err}"
        );
        leave_segment(&run);
        let (cfg, at) = resumable(&run, Some(5000), None).unwrap();
        assert_eq!((at, cfg.learner.total_steps), (0, 5000));
        // A new run there would be refused by its replay: refused here first, with the way on.
        let err = create(&mut pendulum(Mode::Apex), &run).unwrap_err();
        assert!(
            matches!(err, RunError::Exists(_, "replay segments")),
            "{err}"
        );
        assert!(err.to_string().contains("--resume"), "{err}");
    }

    #[test]
    fn a_single_process_run_resumes_only_from_a_checkpoint() {
        let dir = tempfile::tempdir().unwrap();
        let run = dir.path().join("run");
        create(&mut pendulum(Mode::Single), &run).unwrap();
        leave_segment(&run);
        let err = resumable(&run, None, None).unwrap_err();
        assert!(
            matches!(err, RunError::Train(TrainError::NoCheckpoint(_))),
            "{err}"
        );
    }
}
