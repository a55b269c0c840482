//! The learner's hyper-parameters: one struct whose `Default` is the thesis' setting (chapter 3
//! "Ours": OFENet 8×30 Swish with BatchNorm, actor and critics MLP-DenseNet 2×2048, the
//! original SAC/TD3 hyper-parameters). These are the top-level keys and sections of a run's
//! `config.toml` that the learner reads; the whole file (with the keys of the other roles) is
//! `apex_run::TrainConfig`, which flattens this struct into it.

use apex_nets::{DeviceChoice, OfenetConfig, TorsoConfig};
use apex_proto::Algo;
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::time::Duration;

/// `Option<Duration>` as humans write it in TOML: "20m", "90s", "1h 30m".
mod human_duration {
    use serde::{Deserialize, Deserializer, Serializer};
    use std::time::Duration;

    pub fn serialize<S: Serializer>(d: &Option<Duration>, s: S) -> Result<S::Ok, S::Error> {
        match d {
            Some(d) => s.serialize_str(&humantime::format_duration(*d).to_string()),
            None => s.serialize_none(),
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<Duration>, D::Error> {
        let text = String::deserialize(d)?;
        humantime::parse_duration(&text).map(Some).map_err(|e| {
            serde::de::Error::custom(format!("{text:?} is not a duration ({e}), e.g. \"20m\""))
        })
    }
}

/// Where evaluation episodes run.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EvalOn {
    /// On a thread of the learner, on envs of its own (built-in envs only).
    #[default]
    Learner,
    /// On an actor, on its envs: the one the replay names (the lowest id whose link is up)
    /// runs each evaluation the learner orders with its weights, and reports the returns. An
    /// env the learner's host cannot build (`ext:NAME`, a real robot) is evaluated this way.
    Actor,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LearningRates {
    pub actor: f64,
    pub critic: f64,
    pub alpha: f64,
    pub ofenet: f64,
}

impl Default for LearningRates {
    fn default() -> Self {
        Self {
            actor: 3e-4,
            critic: 3e-4,
            alpha: 3e-4,
            ofenet: 3e-4,
        }
    }
}

/// SAC (Haarnoja et al. 2018, "applications" version with a learned temperature).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SacConfig {
    pub initial_alpha: f64,
    pub learn_alpha: bool,
    /// Entropy target; `None` = `-act_dim`.
    pub target_entropy: Option<f64>,
}

impl Default for SacConfig {
    fn default() -> Self {
        Self {
            initial_alpha: 1.0,
            learn_alpha: true,
            target_entropy: None,
        }
    }
}

/// TD3 (Fujimoto et al. 2018).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Td3Config {
    /// Std of the target policy smoothing noise.
    pub policy_noise: f64,
    pub noise_clip: f64,
    /// Critic updates per actor (and target) update.
    pub policy_delay: usize,
    /// Std of the Gaussian exploration noise, in the `[-1, 1]` action space.
    pub exploration_noise: f64,
}

impl Default for Td3Config {
    fn default() -> Self {
        Self {
            policy_noise: 0.2,
            noise_clip: 0.5,
            policy_delay: 2,
            exploration_noise: 0.1,
        }
    }
}

/// Unknown keys are not refused here: the learner reads its keys out of the whole run config.
/// `apex_run::TrainConfig` refuses unknown keys for the file as a whole.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct LearnerConfig {
    /// gymnasium id.
    pub env_id: String,
    pub algo: Algo,
    pub seed: u64,
    /// Env steps of the whole run.
    pub total_steps: usize,
    /// Wall-clock budget of the whole run, resumed sessions included ("20m", "1h 30m"; none
    /// by default): when it is spent the run ends as on Ctrl-C — a final evaluation, a
    /// checkpoint, `summary.json`. With actors running ahead of the learner, env steps no
    /// longer measure a run; the thesis' Table 3.3 compares at a fixed wall-clock budget.
    #[serde(with = "human_duration")]
    pub time_limit: Option<Duration>,
    pub device: DeviceChoice,
    /// Threads the learner's tensor ops may use (large GEMMs are split across them); 0 = every
    /// core.
    pub threads: usize,
    /// Feed the agent OFENet features (`false` = the raw observation, plain SAC/TD3).
    pub use_ofenet: bool,
    pub batch_size: usize,
    pub gamma: f64,
    /// Polyak rate of the target critics (and TD3's target actor).
    pub tau: f64,
    /// OFENet updates on the warm-up data before RL starts (thesis Algorithm 1).
    pub ofenet_pretrain_steps: usize,
    /// Env steps between evaluations.
    pub eval_every: usize,
    pub eval_episodes: usize,
    /// Seconds that must pass between two evaluations; a point of the `eval_every` schedule
    /// that comes sooner waits (0 = none). Actors running ahead reach `eval_every` env steps in
    /// seconds, and each evaluation (`eval_episodes` episodes and the critic's srank) takes the
    /// cores that training shares.
    pub eval_min_interval_s: f64,
    /// Where evaluation episodes run (`learner` or `actor`; the distributed mode only may
    /// take `actor`).
    pub eval_on: EvalOn,
    /// δ of the effective rank `srank_δ` of the critic's penultimate features.
    pub srank_delta: f64,
    /// Env steps between checkpoints; 0 = none by steps.
    pub checkpoint_every: usize,
    /// Seconds between checkpoints (whichever schedule comes first); 0 = none by time. On by
    /// default: a learner that crashes is restarted from its newest checkpoint.
    pub checkpoint_every_s: f64,
    pub lr: LearningRates,
    pub ofenet: OfenetConfig,
    pub actor: TorsoConfig,
    pub critic: TorsoConfig,
    pub sac: SacConfig,
    pub td3: Td3Config,
    /// Distributed (Ape-X) mode: learner grad steps between two weight broadcasts.
    pub publish_weights_every: usize,
    /// Distributed mode: minibatches requested from the replay ahead of the update that
    /// uses them, so sampling overlaps the update.
    pub sample_prefetch: usize,
    /// Run an update's OFENet aux step and its RL step at once, on two of the learner's
    /// threads; the RL step then reads OFENet's features from before this batch's aux step
    /// (one aux step behind Algorithm 1's order). `false`: one after the other.
    pub concurrent_aux: bool,
}

impl Default for LearnerConfig {
    fn default() -> Self {
        Self {
            env_id: "Pendulum-v1".into(),
            algo: Algo::Sac,
            seed: 0,
            total_steps: 1_000_000,
            time_limit: None,
            device: DeviceChoice::Cpu,
            threads: 0,
            use_ofenet: true,
            batch_size: 256,
            gamma: 0.99,
            tau: 0.005,
            ofenet_pretrain_steps: 10_000,
            eval_every: 5_000,
            eval_episodes: 10,
            eval_min_interval_s: 0.0,
            eval_on: EvalOn::Learner,
            srank_delta: 0.01,
            checkpoint_every: 0,
            checkpoint_every_s: 300.0,
            lr: LearningRates::default(),
            ofenet: OfenetConfig::default(),
            actor: TorsoConfig::default(),
            critic: TorsoConfig::default(),
            sac: SacConfig::default(),
            td3: Td3Config::default(),
            publish_weights_every: 100,
            sample_prefetch: 4,
            concurrent_aux: true,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("config key `{key}`: {reason}")]
    Invalid { key: &'static str, reason: String },
    #[error("{path}: {reason}")]
    Parse { path: String, reason: String },
    #[error("cannot read {path}: {source}")]
    Read {
        path: String,
        #[source]
        source: std::io::Error,
    },
}

/// More learner threads than this is a typo, not a machine.
const MAX_THREADS: usize = 1024;

pub fn invalid(key: &'static str, reason: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        key,
        reason: reason.into(),
    }
}

impl LearnerConfig {
    /// The learner's keys of the run config at `path` (a run directory's `config.toml`).
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.display().to_string(),
            source,
        })?;
        let cfg: Self = toml::from_str(&text).map_err(|e| ConfigError::Parse {
            path: path.display().to_string(),
            reason: e.to_string(),
        })?;
        cfg.validate().map_err(|e| ConfigError::Parse {
            path: path.display().to_string(),
            reason: e.to_string(),
        })?;
        Ok(cfg)
    }

    /// First seed of the evaluation episodes: offset from the run seed so evaluation never
    /// replays a training episode, and fixed so every evaluation of a run sees the same starts.
    pub fn eval_seed(&self) -> u64 {
        self.seed.wrapping_add(1_000_000)
    }

    /// The shape of the policy these settings build for an env, as weight snapshots carry it.
    pub fn policy_spec(&self, obs_dim: usize, act_dim: usize) -> apex_nets::PolicySpec {
        apex_nets::PolicySpec {
            kind: self.algo.into(),
            obs_dim,
            act_dim,
            ofenet: self.use_ofenet.then(|| self.ofenet.clone()),
            actor: self.actor.clone(),
        }
    }

    /// Rejects impossible values, naming the key. The env id is checked when the env is built.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let positive = [
            ("total_steps", self.total_steps),
            ("batch_size", self.batch_size),
            ("eval_every", self.eval_every),
            ("eval_episodes", self.eval_episodes),
            ("actor.units", self.actor.units),
            ("critic.units", self.critic.units),
            ("td3.policy_delay", self.td3.policy_delay),
            ("publish_weights_every", self.publish_weights_every),
            ("sample_prefetch", self.sample_prefetch),
        ];
        for (key, v) in positive {
            if v == 0 {
                return Err(invalid(key, "must be positive"));
            }
        }
        if self.time_limit.is_some_and(|t| t.is_zero()) {
            return Err(invalid("time_limit", "must be positive"));
        }
        for (key, s) in [
            ("checkpoint_every_s", self.checkpoint_every_s),
            ("eval_min_interval_s", self.eval_min_interval_s),
        ] {
            if !(s.is_finite() && s >= 0.0) {
                return Err(invalid(key, "must be a number of seconds ≥ 0"));
            }
        }
        if self.use_ofenet {
            if self.ofenet.layers == 0 {
                return Err(invalid("ofenet.layers", "must be positive"));
            }
            if self.ofenet.total_units < self.ofenet.layers {
                return Err(invalid(
                    "ofenet.total_units",
                    format!("must be at least ofenet.layers ({})", self.ofenet.layers),
                ));
            }
            if let Some(tau) = self.ofenet.target_tau
                && !(tau > 0.0 && tau <= 1.0)
            {
                return Err(invalid("ofenet.target_tau", "must be in (0, 1]"));
            }
        }
        if self.threads > MAX_THREADS {
            return Err(invalid(
                "threads",
                format!("must be at most {MAX_THREADS} (0 = every core)"),
            ));
        }
        if !(0.0..1.0).contains(&self.gamma) {
            return Err(invalid("gamma", "must be in [0, 1)"));
        }
        if !(self.tau > 0.0 && self.tau <= 1.0) {
            return Err(invalid("tau", "must be in (0, 1]"));
        }
        for (key, lr) in [
            ("lr.actor", self.lr.actor),
            ("lr.critic", self.lr.critic),
            ("lr.alpha", self.lr.alpha),
            ("lr.ofenet", self.lr.ofenet),
        ] {
            if !(lr.is_finite() && lr > 0.0) {
                return Err(invalid(key, "must be a positive number"));
            }
        }
        if !(self.srank_delta > 0.0 && self.srank_delta < 1.0) {
            return Err(invalid("srank_delta", "must be in (0, 1)"));
        }
        if !(self.sac.initial_alpha.is_finite() && self.sac.initial_alpha > 0.0) {
            return Err(invalid("sac.initial_alpha", "must be positive"));
        }
        for (key, v) in [
            ("td3.policy_noise", self.td3.policy_noise),
            ("td3.noise_clip", self.td3.noise_clip),
            ("td3.exploration_noise", self.td3.exploration_noise),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(invalid(key, "must be a non-negative number"));
            }
        }
        Ok(())
    }

    /// Checks the config against the env it trains on.
    pub fn validate_for(&self, spec: &apex_proto::RunSpec) -> Result<(), ConfigError> {
        match self
            .ofenet
            .target_dims
            .iter()
            .find(|&&d| d >= spec.obs_dim())
        {
            Some(&d) if self.use_ofenet => Err(invalid(
                "ofenet.target_dims",
                format!(
                    "dimension {d} is outside the {}-dim observation",
                    spec.obs_dim()
                ),
            )),
            _ => Ok(()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn impossible_values_name_the_key() {
        let cfg = LearnerConfig {
            gamma: 1.5,
            ..LearnerConfig::default()
        };
        assert!(cfg.validate().unwrap_err().to_string().contains("`gamma`"));
        let cfg = LearnerConfig {
            threads: 1 << 20,
            ..LearnerConfig::default()
        };
        let err = cfg.validate().unwrap_err().to_string();
        assert!(err.contains("`threads`"), "{err}");
        let mut cfg = LearnerConfig::default();
        cfg.critic.units = 0;
        let err = cfg.validate().unwrap_err().to_string();
        assert!(err.contains("critic.units"), "{err}");
        let cfg = LearnerConfig {
            eval_min_interval_s: f64::NAN,
            ..LearnerConfig::default()
        };
        let err = cfg.validate().unwrap_err().to_string();
        assert!(err.contains("`eval_min_interval_s`"), "{err}");
        LearnerConfig::default().validate().unwrap();
    }

    #[test]
    fn reads_its_keys_out_of_a_whole_run_config() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("config.toml");
        std::fs::write(
            &path,
            "batch_size = 64\nnum_envs = 3\n[actors]\ncount = 5\n",
        )
        .unwrap();
        assert_eq!(LearnerConfig::from_file(&path).unwrap().batch_size, 64);
        std::fs::write(&path, "batch_size = -1\n").unwrap();
        let err = LearnerConfig::from_file(&path).unwrap_err().to_string();
        assert!(
            err.contains("batch_size") && err.contains("config.toml"),
            "{err}"
        );
    }
}
