//! Every hyper-parameter of a run, in one struct whose `Default` is the thesis' setting
//! (chapter 3 "Ours": OFENet 8×30 Swish with BatchNorm, actor and critics MLP-DenseNet 2×2048,
//! the original SAC/TD3 hyper-parameters). Presets (`presets/*.toml`), a `--config` file and flags override
//! it in that order; unknown keys are errors.

use apex_actor::{ActorsConfig, Exploration};
use apex_nets::{DeviceChoice, OfenetConfig, TorsoConfig};
use apex_replay::{PrioritizedConfig, RateLimiter, RateLimiterConfig};
use apex_telemetry::process::MetricsConfig;
use apex_transport::TransportConfig;
use serde::{Deserialize, Serialize};
use std::path::Path;

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Algo {
    #[default]
    Sac,
    Td3,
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

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// gymnasium id.
    pub env_id: String,
    pub algo: Algo,
    pub seed: u64,
    /// Env steps of the whole run.
    pub total_steps: usize,
    pub device: DeviceChoice,
    /// Threads the learner's tensor ops may use (large GEMMs are split across them); 0 = every
    /// core.
    pub threads: usize,
    /// Envs stepped together by the single-process trainer.
    pub num_envs: usize,
    /// Feed the agent OFENet features (`false` = the raw observation, plain SAC/TD3).
    pub use_ofenet: bool,
    pub batch_size: usize,
    pub replay_capacity: usize,
    pub gamma: f64,
    /// Polyak rate of the target critics (and TD3's target actor).
    pub tau: f64,
    /// Uniform random actions before the policy acts.
    pub random_steps: usize,
    /// OFENet updates on the random data before RL starts (thesis Algorithm 1).
    pub ofenet_pretrain_steps: usize,
    /// (OFENet + RL) updates per env step once training starts.
    pub updates_per_step: usize,
    /// Env steps between evaluations.
    pub eval_every: usize,
    pub eval_episodes: usize,
    /// δ of the effective rank `srank_δ` of the critic's penultimate features.
    pub srank_delta: f64,
    /// Env steps between checkpoints; 0 = only at the end.
    pub checkpoint_every: usize,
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
    /// Distributed mode: the actor processes.
    pub actors: ActorsConfig,
    /// Distributed mode: the replay server's prioritized replay.
    pub prioritized: PrioritizedConfig,
    /// Distributed mode: the replay ratio. `min_size` plays the role of `random_steps` (the
    /// replay serves nothing before it holds that many warm-up transitions), and
    /// `samples_per_insert = batch_size × updates_per_step` keeps the single-process ratio.
    pub rate_limiter: RateLimiterConfig,
    /// Distributed mode: limits of the shared-memory services.
    pub transport: TransportConfig,
    /// Distributed mode: the ports of each process's Prometheus `/metrics`.
    pub metrics: MetricsConfig,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            env_id: "Pendulum-v1".into(),
            algo: Algo::Sac,
            seed: 0,
            total_steps: 1_000_000,
            device: DeviceChoice::Cpu,
            threads: 0,
            num_envs: 1,
            use_ofenet: true,
            batch_size: 256,
            replay_capacity: 1_000_000,
            gamma: 0.99,
            tau: 0.005,
            random_steps: 10_000,
            ofenet_pretrain_steps: 10_000,
            updates_per_step: 1,
            eval_every: 5_000,
            eval_episodes: 10,
            srank_delta: 0.01,
            checkpoint_every: 0,
            lr: LearningRates::default(),
            ofenet: OfenetConfig::default(),
            actor: TorsoConfig::default(),
            critic: TorsoConfig::default(),
            sac: SacConfig::default(),
            td3: Td3Config::default(),
            publish_weights_every: 100,
            sample_prefetch: 4,
            actors: ActorsConfig::default(),
            prioritized: PrioritizedConfig::default(),
            rate_limiter: RateLimiterConfig::default(),
            transport: TransportConfig::default(),
            metrics: MetricsConfig::default(),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("config key `{key}`: {reason}")]
    Invalid { key: &'static str, reason: String },
    #[error("{path}: {source}")]
    Parse {
        path: String,
        #[source]
        source: Box<toml::de::Error>,
    },
    #[error("cannot read {path}: {source}")]
    Read {
        path: String,
        #[source]
        source: std::io::Error,
    },
}

/// More learner threads than this is a typo, not a machine.
const MAX_THREADS: usize = 1024;

fn invalid(key: &'static str, reason: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        key,
        reason: reason.into(),
    }
}

macro_rules! mujoco_preset {
    ($id:literal, $extra:literal) => {
        (
            $id,
            concat!(
                "env_id = \"",
                $id,
                "\"\n",
                $extra,
                include_str!("../presets/mujoco-v5.toml")
            ),
        )
    };
}

/// Presets shipped in the binary, picked by env id when no `--config` is given: sizes that
/// learn the classic-control tasks in minutes on two cores, and the MuJoCo tasks' setting.
const PRESETS: &[(&str, &str)] = &[
    ("Pendulum-v1", include_str!("../presets/Pendulum-v1.toml")),
    (
        "MountainCarContinuous-v0",
        include_str!("../presets/MountainCarContinuous-v0.toml"),
    ),
    mujoco_preset!("HalfCheetah-v5", ""),
    mujoco_preset!("Hopper-v5", "ofenet.layers = 6\n"),
    mujoco_preset!("Walker2d-v5", "ofenet.layers = 6\n"),
    mujoco_preset!("Ant-v5", "ofenet.layers = 6\n"),
    mujoco_preset!("Humanoid-v5", ""),
];

impl TrainConfig {
    /// Parses TOML layered on the paper defaults.
    pub fn from_toml(text: &str, origin: &str) -> Result<Self, ConfigError> {
        toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: origin.to_string(),
            source: Box::new(e),
        })
    }

    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_toml(&text, &path.display().to_string())
    }

    /// The embedded preset for `env_id`, or the paper defaults for that env.
    pub fn preset(env_id: &str) -> Self {
        PRESETS
            .iter()
            .find(|(id, _)| *id == env_id)
            .and_then(|(id, text)| Self::from_toml(text, id).ok())
            .unwrap_or_else(|| Self {
                env_id: env_id.to_string(),
                ..Self::default()
            })
    }

    /// Fills in what the env decides where the config leaves it open: OFENet predicts
    /// `env.aux_target_dims()` (the paper leaves out Ant's and Humanoid's contact forces) unless
    /// `ofenet.target_dims` names dims. A new run calls this before writing its `config.toml`.
    pub fn apply_env_defaults(&mut self, env: &dyn apex_envs::Env) {
        if self.ofenet.target_dims.is_empty()
            && let Some(dims) = env.aux_target_dims()
        {
            self.ofenet.target_dims = dims;
        }
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).unwrap_or_else(|e| format!("# unserialisable config: {e}\n"))
    }

    /// First seed of the evaluation episodes: offset from the run seed so evaluation never
    /// replays a training episode, and fixed so every evaluation of a run sees the same starts.
    pub fn eval_seed(&self) -> u64 {
        self.seed.wrapping_add(1_000_000)
    }

    /// How the trainer's collector explores.
    pub fn exploration(&self) -> Exploration {
        match self.algo {
            Algo::Sac => Exploration::Sample,
            Algo::Td3 => Exploration::Gaussian {
                sigma: self.td3.exploration_noise as f32,
            },
        }
    }

    /// Rejects impossible values, naming the key. The env id is checked when the env is built.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let positive = [
            ("total_steps", self.total_steps),
            ("num_envs", self.num_envs),
            ("batch_size", self.batch_size),
            ("replay_capacity", self.replay_capacity),
            ("updates_per_step", self.updates_per_step),
            ("eval_every", self.eval_every),
            ("eval_episodes", self.eval_episodes),
            ("actor.units", self.actor.units),
            ("critic.units", self.critic.units),
            ("td3.policy_delay", self.td3.policy_delay),
            ("publish_weights_every", self.publish_weights_every),
            ("sample_prefetch", self.sample_prefetch),
            ("actors.count", self.actors.count),
            ("actors.envs_per_actor", self.actors.envs_per_actor),
            ("actors.flush_rows", self.actors.flush_rows),
        ];
        for (key, v) in positive {
            if v == 0 {
                return Err(invalid(key, "must be positive"));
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
        self.prioritized
            .validate()
            .map_err(|e| invalid("prioritized", e.to_string()))?;
        RateLimiter::new(self.rate_limiter.clone())
            .map_err(|e| invalid("rate_limiter", e.to_string()))?;
        let rl = &self.rate_limiter;
        let burst =
            (self.actors.flush_rows as f64 * rl.samples_per_insert).max(self.batch_size as f64);
        if rl.samples_per_insert > 0.0 && rl.tolerance < burst {
            return Err(invalid(
                "rate_limiter.tolerance",
                format!(
                    "must cover one actor batch (actors.flush_rows × samples_per_insert = {burst}), or inserts could stall"
                ),
            ));
        }
        if self.transport.max_actors < self.actors.count {
            return Err(invalid(
                "transport.max_actors",
                format!("must be at least actors.count ({})", self.actors.count),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_parse_and_validate() {
        for (id, text) in PRESETS {
            let cfg = TrainConfig::from_toml(text, id).unwrap();
            assert_eq!(cfg.env_id, *id);
            cfg.validate().unwrap();
        }
        TrainConfig::default().validate().unwrap();
        let hopper = TrainConfig::preset("Hopper-v5");
        assert_eq!((hopper.actor.units, hopper.ofenet.layers), (256, 6));
        assert_eq!(TrainConfig::preset("HalfCheetah-v5").ofenet.layers, 8);
        assert_eq!(TrainConfig::preset("Swimmer-v5").actor.units, 2048);
    }

    #[test]
    fn unknown_keys_are_errors_that_name_the_key() {
        let err = TrainConfig::from_toml("batch_sise = 3", "run.toml").unwrap_err();
        assert!(err.to_string().contains("batch_sise"), "{err}");
        let err = TrainConfig::from_toml("[actor]\nunits = 3\nwidth = 2", "run.toml").unwrap_err();
        assert!(err.to_string().contains("width"), "{err}");
    }

    #[test]
    fn impossible_values_name_the_key() {
        let err = TrainConfig::from_toml("batch_size = -1", "run.toml").unwrap_err();
        assert!(err.to_string().contains("batch_size"), "{err}");
        let cfg = TrainConfig {
            gamma: 1.5,
            ..TrainConfig::default()
        };
        assert!(cfg.validate().unwrap_err().to_string().contains("`gamma`"));
        let cfg = TrainConfig {
            threads: 1 << 20,
            ..TrainConfig::default()
        };
        assert!(
            cfg.validate()
                .unwrap_err()
                .to_string()
                .contains("`threads`")
        );
        let mut cfg = TrainConfig::default();
        cfg.critic.units = 0;
        assert!(
            cfg.validate()
                .unwrap_err()
                .to_string()
                .contains("critic.units")
        );
    }

    /// An env whose last two observation dims are contact forces.
    struct WithContacts(apex_envs::RunSpec);

    impl apex_envs::Env for WithContacts {
        fn spec(&self) -> &apex_envs::RunSpec {
            &self.0
        }
        fn reset(&mut self, _: Option<u64>, _: &mut [f32]) -> Result<(), apex_envs::EnvError> {
            Ok(())
        }
        fn step(
            &mut self,
            _: &[f32],
            _: &mut [f32],
        ) -> Result<apex_envs::Outcome, apex_envs::EnvError> {
            Err(apex_envs::EnvError::NotReset(self.0.env_id.clone()))
        }
        fn aux_target_dims(&self) -> Option<Vec<usize>> {
            Some(vec![0, 1])
        }
    }

    #[test]
    fn the_env_picks_ofenets_targets_unless_the_config_names_them() {
        let env = WithContacts(apex_envs::RunSpec {
            env_id: "Contacts-v0".into(),
            observation_space: apex_envs::BoxSpace::uniform(4, -1.0, 1.0),
            action_space: apex_envs::BoxSpace::uniform(1, -1.0, 1.0),
            max_episode_steps: 10,
        });
        let mut cfg = TrainConfig::default();
        cfg.apply_env_defaults(&env);
        assert_eq!(cfg.ofenet.target_dims, vec![0, 1]);
        cfg.ofenet.target_dims = vec![3];
        cfg.apply_env_defaults(&env);
        assert_eq!(cfg.ofenet.target_dims, vec![3]);
        let mut pendulum = TrainConfig::preset("Pendulum-v1");
        pendulum.apply_env_defaults(&*apex_envs::make("Pendulum-v1").unwrap());
        assert!(pendulum.ofenet.target_dims.is_empty());
    }

    #[test]
    fn round_trips_through_toml() {
        let cfg = TrainConfig::preset("Pendulum-v1");
        assert_eq!(TrainConfig::from_toml(&cfg.to_toml(), "x").unwrap(), cfg);
    }
}
