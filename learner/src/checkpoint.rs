//! Checkpoints. A checkpoint is a directory:
//!
//! | file | content |
//! |---|---|
//! | `model.safetensors` | every network, keys = field paths (`actor.torso.layers.0.weight`, `critic_target.q1.out.bias`, `ofenet.phi_s.norms.0.running_mean`, …); Linear weights are `[in, out]`. Loads with `safetensors.torch.load_file`. |
//! | `optim-{ofenet,actor,critic,alpha}.safetensors` | Adam moments per parameter id (format in `adam.rs`) |
//! | `replay.safetensors` | single-process runs: the replay buffer (format in `apex_replay::snapshot`); the replay server of a distributed run keeps its own data |
//! | `state.json` | [`TrainState`]: counters, best return, the probe |
//! | `config.toml` | the learner's keys of the run config ([`LearnerConfig`]) |
//!
//! The probe is a few observations and the greedy actions the saved policy gives them; loading
//! recomputes and compares them bit for bit, so a checkpoint that does not restore exactly the
//! saved policy is refused.
//!
//! A checkpoint is written to `<dir>.tmp`, its files and that directory fsynced, then renamed
//! into place (and the run directory fsynced): a power cut leaves either the old or the new one
//! whole. Two generations are kept: the one a new checkpoint replaces becomes `<dir>.old`, and
//! a run resumes from the newest that loads, falling back to the one before (logged) when the
//! newest is damaged.

use crate::adam::{Adam, AdamConfig};
use crate::agent::{Agent, OPTIMISERS};
use crate::config::{ConfigError, LearnerConfig};
use apex_nets::burn::store::{ModuleSnapshot, SafetensorsStore};
use apex_nets::burn::tensor::Device;
use apex_replay::ReplayBuffer;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Counters and bookkeeping that make `--resume` continue where the run stopped.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TrainState {
    pub env_steps: u64,
    pub grad_steps: u64,
    pub aux_steps: u64,
    pub episodes: u64,
    pub ofenet_pretrained: bool,
    pub best_eval_return: Option<f64>,
    /// Wall time of the run so far, summed over resumes.
    pub wall_s: f64,
    pub probe: Probe,
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Probe {
    pub obs: Vec<f32>,
    pub actions: Vec<f32>,
}

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("checkpoint {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("checkpoint {path}: {reason}")]
    Invalid { path: String, reason: String },
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    File(#[from] apex_proto::FileError),
    #[error(transparent)]
    Env(#[from] apex_envs::EnvError),
    #[error(transparent)]
    Device(#[from] apex_nets::DeviceError),
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Io {
        path: path.display().to_string(),
        source,
    }
}

fn invalid(path: &Path, reason: impl ToString) -> CheckpointError {
    CheckpointError::Invalid {
        path: path.display().to_string(),
        reason: reason.to_string(),
    }
}

fn optim_file(dir: &Path, name: &str) -> PathBuf {
    dir.join(format!("optim-{name}.safetensors"))
}

/// Writes a checkpoint of `agent`, `replay` (where this process owns one) and `state` to
/// `dir`, replacing any there. If a write fails (a full disk, an I/O error), `dir` is left as
/// it was and the partial copy is removed, so that it does not hold the space a retry needs.
pub fn save(
    dir: &Path,
    agent: &Agent,
    replay: Option<&ReplayBuffer>,
    state: &TrainState,
) -> Result<(), CheckpointError> {
    let tmp = dir.with_extension("tmp");
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
    }
    if let Err(e) = write_new(&tmp, agent, replay, state) {
        let _ = std::fs::remove_dir_all(&tmp);
        return Err(e);
    }
    swap_in(&tmp, dir)
}

/// A complete checkpoint in `tmp`.
fn write_new(
    tmp: &Path,
    agent: &Agent,
    replay: Option<&ReplayBuffer>,
    state: &TrainState,
) -> Result<(), CheckpointError> {
    std::fs::create_dir_all(tmp).map_err(io(tmp))?;
    let mut store = SafetensorsStore::from_file(tmp.join("model.safetensors"))
        .metadata("env_id", agent.config().env_id.clone());
    agent
        .nets()
        .save_into(&mut store)
        .map_err(|e| invalid(tmp, e))?;
    for (name, optim) in OPTIMISERS.iter().zip(agent.optimizers()) {
        optim.save(&optim_file(tmp, name))?;
    }
    if let Some(replay) = replay {
        replay.save(&tmp.join(REPLAY))?;
    }
    let json = serde_json::to_string_pretty(state).map_err(|e| invalid(tmp, e))?;
    std::fs::write(tmp.join("state.json"), json).map_err(io(tmp))?;
    let cfg = toml::to_string_pretty(agent.config()).map_err(|e| invalid(tmp, e))?;
    std::fs::write(tmp.join("config.toml"), cfg).map_err(io(tmp))?;
    for entry in std::fs::read_dir(tmp).map_err(io(tmp))? {
        sync(&entry.map_err(io(tmp))?.path())?;
    }
    sync(tmp)
}

fn sync(path: &Path) -> Result<(), CheckpointError> {
    apex_proto::fsync(path).map_err(io(path))
}

/// Replaces `dir` by the complete checkpoint in `tmp`; the one it replaces becomes the
/// generation before it.
fn swap_in(tmp: &Path, dir: &Path) -> Result<(), CheckpointError> {
    // Never a moment without a complete checkpoint on disk.
    let old = previous(dir);
    if dir.exists() {
        if old.exists() {
            std::fs::remove_dir_all(&old).map_err(io(&old))?;
        }
        std::fs::rename(dir, &old).map_err(io(dir))?;
    }
    std::fs::rename(tmp, dir).map_err(io(dir))?;
    match dir.parent() {
        Some(run) if !run.as_os_str().is_empty() => sync(run),
        _ => Ok(()),
    }
}

/// The generation before checkpoint `dir`, which [`save`] keeps.
pub fn previous(dir: &Path) -> PathBuf {
    dir.with_extension("old")
}

const REPLAY: &str = "replay.safetensors";

/// A restored checkpoint.
pub struct Restored {
    pub cfg: LearnerConfig,
    pub agent: Agent,
    /// The replay of a single-process run.
    pub replay: Option<ReplayBuffer>,
    pub state: TrainState,
}

/// The checkpoints of a run directory, newest first: `checkpoint/` and the generation before
/// it, each where it has a `state.json` (a kill between [`save`]'s renames leaves the older
/// one alone).
pub fn generations(run_dir: &Path) -> Vec<PathBuf> {
    let dir = run_dir.join("checkpoint");
    let old = previous(&dir);
    [dir, old]
        .into_iter()
        .filter(|d| d.join("state.json").exists())
        .collect()
}

/// The newest checkpoint of a run directory, if it has one.
pub fn find(run_dir: &Path) -> Option<PathBuf> {
    generations(run_dir).into_iter().next()
}

/// Each generation of `run_dir` in turn, newest first, until `open` takes one: a damaged one
/// is logged and the one before it tried. `Ok(None)`: no checkpoint; the newest's error when
/// none opens.
fn newest<T>(
    run_dir: &Path,
    mut open: impl FnMut(&Path) -> Result<T, CheckpointError>,
) -> Result<Option<(PathBuf, T)>, CheckpointError> {
    let mut first_error = None;
    for dir in generations(run_dir) {
        match open(&dir) {
            Ok(t) => {
                if let Some(e) = &first_error {
                    tracing::warn!(checkpoint = %dir.display(), "the newest checkpoint is damaged ({e}): falling back to the generation before it");
                }
                return Ok(Some((dir, t)));
            }
            Err(e) => {
                first_error.get_or_insert(e);
            }
        }
    }
    first_error.map_or(Ok(None), Err)
}

/// Restores the newest checkpoint of `run_dir` that loads ([`restore`]).
pub fn restore_newest(run_dir: &Path) -> Result<Option<(PathBuf, Restored)>, CheckpointError> {
    newest(run_dir, restore)
}

/// The counters of the newest checkpoint of `run_dir` whose `state.json` reads.
pub fn newest_state(run_dir: &Path) -> Result<Option<TrainState>, CheckpointError> {
    Ok(newest(run_dir, read_state)?.map(|(_, s)| s))
}

/// The counters of a checkpoint (`state.json`), without loading its networks.
pub fn read_state(dir: &Path) -> Result<TrainState, CheckpointError> {
    let path = dir.join("state.json");
    let text = std::fs::read_to_string(&path).map_err(io(&path))?;
    serde_json::from_str(&text).map_err(|e| invalid(&path, e))
}

/// Restores a checkpoint with the config and device it records, for the env spec of its run
/// (`spec.json` of the run directory it lies in; for a checkpoint elsewhere, the spec of the
/// built-in env it names).
pub fn restore(dir: &Path) -> Result<Restored, CheckpointError> {
    let cfg = config(dir)?;
    let run_spec = dir.parent().map(|run| run.join("spec.json"));
    let spec = match run_spec.filter(|p| p.exists()) {
        Some(path) => {
            let text = std::fs::read_to_string(&path).map_err(io(&path))?;
            serde_json::from_str::<apex_proto::RunSpec>(&text).map_err(|e| invalid(&path, e))?
        }
        None => apex_envs::make(&cfg.env_id)?.spec().clone(),
    };
    let data = apex_nets::device(cfg.device)?;
    load(dir, &cfg, spec.obs_dim(), spec.act_dim(), data)
}

/// Reads (and validates) the learner config of a checkpoint.
pub fn config(dir: &Path) -> Result<LearnerConfig, CheckpointError> {
    Ok(LearnerConfig::from_file(&dir.join("config.toml"))?)
}

/// Restores a checkpoint written by [`save`] and verifies its probe.
pub fn load(
    dir: &Path,
    cfg: &LearnerConfig,
    obs_dim: usize,
    act_dim: usize,
    data: Device,
) -> Result<Restored, CheckpointError> {
    let state = read_state(dir)?;
    let mut agent = Agent::new(cfg, obs_dim, act_dim, data);
    let model = dir.join("model.safetensors");
    if !model.exists() {
        return Err(invalid(&model, "missing"));
    }
    let mut nets = agent.nets();
    let mut store = SafetensorsStore::from_file(&model);
    // Either file may be the damaged one: a config.toml cut short still parses, with the
    // default network sizes, and then the weights do not fit.
    let config_file = dir.join("config.toml");
    let misfit = |what: String| {
        invalid(
            &model,
            format!(
                "does not hold the networks {} describes: {what}",
                config_file.display()
            ),
        )
    };
    let applied = nets
        .load_from(&mut store)
        .map_err(|e| misfit(e.to_string()))?;
    if !applied.missing.is_empty() || !applied.errors.is_empty() || !applied.unused.is_empty() {
        return Err(misfit(format!(
            "missing {:?}, unused {:?}, errors {:?}",
            applied.missing.iter().map(|m| &m.0).collect::<Vec<_>>(),
            applied.unused,
            applied.errors
        )));
    }
    agent.set_nets(nets);
    // Parameter ids are unique across the agent's networks, so every state checks against all.
    let nets = agent.nets();
    for (name, slot) in OPTIMISERS.iter().zip(agent.optimizers_mut()) {
        let path = optim_file(dir, name);
        let adam = Adam::load(AdamConfig::default(), &path)?;
        adam.check(&nets).map_err(|reason| invalid(&path, reason))?;
        *slot = adam;
    }
    agent.grad_steps = state.grad_steps;
    agent.aux_steps = state.aux_steps;
    let replay_file = dir.join(REPLAY);
    let replay = replay_file
        .exists()
        .then(|| ReplayBuffer::load(&replay_file, obs_dim, act_dim))
        .transpose()?;
    let (p, state_file) = (&state.probe, dir.join("state.json"));
    let rows = p.obs.len() / obs_dim.max(1);
    if p.obs.len() % obs_dim.max(1) != 0 || p.actions.len() != rows * act_dim {
        return Err(invalid(
            &state_file,
            format!(
                "the probe's {} observation and {} action values are not whole rows of {obs_dim} and {act_dim}",
                p.obs.len(),
                p.actions.len()
            ),
        ));
    }
    if !p.obs.iter().all(|x| x.is_finite()) {
        return Err(invalid(
            &state_file,
            "the probe's observations are not finite",
        ));
    }
    if !state.probe.obs.is_empty() {
        let actions = agent.policy().act(&state.probe.obs, None);
        if actions != state.probe.actions {
            return Err(invalid(
                dir,
                "the restored policy does not reproduce the saved probe actions",
            ));
        }
    }
    Ok(Restored {
        cfg: cfg.clone(),
        agent,
        replay,
        state,
    })
}
