//! The whole config of a run, `config.toml` in its run directory: the learner's keys
//! ([`LearnerConfig`], flattened to the top level and its sections), the single-process mode's
//! collection keys, and the distributed mode's sections for the actors, the replay server,
//! the transport and the metrics ports. Every role reads its own part of the same file; this
//! struct is the one that knows all of it, so it is where unknown keys are refused.
//!
//! A run's config is built in layers (see [`resolve`]): the thesis defaults, then the embedded
//! preset of the env (`presets/*.toml`), then a `--config` file, then flags. Each layer only
//! sets the keys it names; tables merge key by key.

use apex_actor::{ActorsConfig, Exploration};
use apex_learner::config::{EvalOn, invalid};
use apex_learner::{ConfigError, LearnerConfig};
use apex_process::MetricsConfig;
use apex_proto::{Algo, Mode};
use apex_replay::segments::PersistConfig;
use apex_replay::{PrioritizedConfig, RateLimiter, RateLimiterConfig};
use apex_transport::TransportConfig;
use serde::{Deserialize, Serialize};
use std::path::Path;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct TrainConfig {
    /// How the run is laid out over processes; `--resume` continues it in the same mode.
    pub mode: Mode,
    #[serde(flatten)]
    pub learner: LearnerConfig,
    /// Single-process mode: envs stepped together.
    pub num_envs: usize,
    /// Single-process mode: transitions the uniform replay keeps.
    pub replay_capacity: usize,
    /// Single-process mode: uniform random actions before the policy acts.
    pub random_steps: usize,
    /// Single-process mode: (OFENet + RL) updates per env step once training starts.
    pub updates_per_step: usize,
    /// Distributed mode: the actor processes.
    pub actors: ActorsConfig,
    /// Distributed mode: the replay server's prioritized replay.
    pub prioritized: PrioritizedConfig,
    /// Distributed mode: the replay ratio. `min_size` plays the role of `random_steps` (the
    /// replay serves nothing before it holds that many warm-up transitions), and
    /// `samples_per_insert = batch_size × updates_per_step` keeps the single-process ratio.
    pub rate_limiter: RateLimiterConfig,
    /// Distributed mode: the replay's segments on disk (what survives a crash of the replay).
    pub persistence: PersistConfig,
    /// Distributed mode: limits of the shared-memory services.
    pub transport: TransportConfig,
    /// Distributed mode: the ports of each process's Prometheus `/metrics`.
    pub metrics: MetricsConfig,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            mode: Mode::Apex,
            learner: LearnerConfig::default(),
            num_envs: 1,
            replay_capacity: 1_000_000,
            random_steps: 10_000,
            updates_per_step: 1,
            actors: ActorsConfig::default(),
            prioritized: PrioritizedConfig::default(),
            rate_limiter: RateLimiterConfig::default(),
            persistence: PersistConfig::default(),
            transport: TransportConfig::default(),
            metrics: MetricsConfig::default(),
        }
    }
}

/// Keys only the single-process mode reads, and the key the distributed mode reads instead.
const SINGLE_ONLY: &[(&str, &str)] = &[
    ("replay_capacity", "prioritized.capacity"),
    ("random_steps", "rate_limiter.min_size"),
    ("updates_per_step", "rate_limiter.samples_per_insert"),
    ("num_envs", "actors.envs_per_actor"),
];

/// Keys (and sections) only the distributed mode reads.
const APEX_ONLY: &[&str] = &[
    "actors",
    "prioritized",
    "rate_limiter",
    "persistence",
    "transport",
    "metrics",
    "publish_weights_every",
    "sample_prefetch",
];

/// The MuJoCo tasks' setting, shared by their presets.
const MUJOCO: &str = include_str!("../presets/mujoco-v5.toml");
/// Every env served by another process (`ext:NAME`).
const EXT: &str = include_str!("../presets/ext.toml");

/// Presets shipped in the binary, picked by env id: layers of TOML merged in order, then the
/// env id. Sizes that learn the classic-control tasks in minutes on two cores, and the
/// MuJoCo tasks' setting (6 OFENet layers for Hopper, Walker2d and Ant, as the paper).
const PRESETS: &[(&str, &[&str])] = &[
    (
        "Pendulum-v1",
        &[include_str!("../presets/Pendulum-v1.toml")],
    ),
    (
        "MountainCarContinuous-v0",
        &[include_str!("../presets/MountainCarContinuous-v0.toml")],
    ),
    ("HalfCheetah-v5", &[MUJOCO]),
    ("Hopper-v5", &[MUJOCO, "ofenet.layers = 6"]),
    ("Walker2d-v5", &[MUJOCO, "ofenet.layers = 6"]),
    ("Ant-v5", &[MUJOCO, "ofenet.layers = 6"]),
    ("Humanoid-v5", &[MUJOCO]),
];

fn parse_table(text: &str, origin: &str) -> Result<toml::Table, ConfigError> {
    text.parse::<toml::Table>().map_err(|e| ConfigError::Parse {
        path: origin.to_string(),
        reason: e.to_string(),
    })
}

fn read_table(path: &Path) -> Result<toml::Table, ConfigError> {
    let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
        path: path.display().to_string(),
        source,
    })?;
    parse_table(&text, &path.display().to_string())
}

/// `over`'s keys on top of `base`, tables merged key by key.
fn merge(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

/// Dotted paths of the keys in `input` that `known` lacks.
fn unknown_keys(input: &toml::Table, known: &toml::Table, prefix: &str, out: &mut Vec<String>) {
    for (k, v) in input {
        let path = format!("{prefix}{k}");
        match (known.get(k), v) {
            (None, _) => out.push(path),
            (Some(toml::Value::Table(kt)), toml::Value::Table(it)) => {
                unknown_keys(it, kt, &format!("{path}."), out)
            }
            _ => {}
        }
    }
}

/// Whether `table` sets the dotted `key`.
fn sets(table: &toml::Table, key: &str) -> bool {
    match key.split_once('.') {
        None => table.contains_key(key),
        Some((head, rest)) => {
            matches!(table.get(head), Some(toml::Value::Table(t)) if sets(t, rest))
        }
    }
}

impl TrainConfig {
    /// A config from one layer of TOML on the thesis defaults; unknown keys name `origin`.
    pub fn from_table(table: toml::Table, origin: &str) -> Result<Self, ConfigError> {
        let parse = |reason: String| ConfigError::Parse {
            path: origin.to_string(),
            reason,
        };
        let cfg: Self = table.clone().try_into().map_err(|e: toml::de::Error| {
            // Through the flattened learner keys serde loses the key's name; reading those
            // keys alone finds it.
            let text = toml::to_string(&table).unwrap_or_default();
            match toml::from_str::<LearnerConfig>(&text) {
                Err(keyed) => parse(keyed.to_string()),
                Ok(_) => parse(e.to_string()),
            }
        })?;
        // Serde cannot refuse unknown keys through a flattened struct: what the config does
        // not write back out, it did not read.
        let known = toml::Table::try_from(&cfg).map_err(|e| parse(e.to_string()))?;
        let mut unknown = Vec::new();
        unknown_keys(&table, &known, "", &mut unknown);
        if !unknown.is_empty() {
            return Err(parse(format!("unknown key `{}`", unknown.join("`, `"))));
        }
        Ok(cfg)
    }

    pub fn from_toml(text: &str, origin: &str) -> Result<Self, ConfigError> {
        Self::from_table(parse_table(text, origin)?, origin)
    }

    /// The config of a run directory (its `config.toml`).
    pub fn from_run_dir(run_dir: &Path) -> Result<Self, ConfigError> {
        let path = run_dir.join("config.toml");
        Self::from_table(read_table(&path)?, &path.display().to_string())
    }

    /// The embedded preset for `env_id` on the thesis defaults, or the defaults alone for an
    /// env without one.
    pub fn preset(env_id: &str) -> Result<Self, ConfigError> {
        Self::from_table(preset_table(env_id)?, &format!("the {env_id} preset"))
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).unwrap_or_else(|e| format!("# unserialisable config: {e}\n"))
    }

    /// Fills in what the env decides where the config leaves it open: OFENet predicts the
    /// env's `aux_target_dims` (the paper leaves out Ant's and Humanoid's contact forces; a
    /// served env's spec may name them) unless `ofenet.target_dims` names dims. A new run
    /// calls this before writing its `config.toml`.
    pub fn apply_env_defaults(&mut self, aux_target_dims: Option<Vec<usize>>) {
        let ofenet = &mut self.learner.ofenet;
        if ofenet.target_dims.is_empty()
            && let Some(dims) = aux_target_dims
        {
            ofenet.target_dims = dims;
        }
    }

    /// How the single-process mode's collector explores.
    pub fn exploration(&self) -> Exploration {
        match self.learner.algo {
            Algo::Sac => Exploration::Sample,
            Algo::Td3 => Exploration::Gaussian {
                sigma: self.learner.td3.exploration_noise as f32,
            },
        }
    }

    /// Rejects impossible values, naming the key. The env id is checked when the env is built.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.learner.validate()?;
        let served = apex_actor::ext_env::served_name(&self.learner.env_id).is_some();
        match (served, self.mode, self.learner.eval_on) {
            (true, Mode::Single, _) => {
                return Err(invalid(
                    "mode",
                    "an ext: env is served to actors of the distributed mode (leave out --no-apex)",
                ));
            }
            (true, _, EvalOn::Learner) => {
                return Err(invalid(
                    "eval_on",
                    "an ext: env is evaluated where it is served: eval_on = \"actor\"",
                ));
            }
            (false, Mode::Single, EvalOn::Actor) => {
                return Err(invalid(
                    "eval_on",
                    "the single-process mode has no actors: eval_on = \"learner\"",
                ));
            }
            _ => {}
        }
        let positive = [
            ("num_envs", self.num_envs),
            ("replay_capacity", self.replay_capacity),
            ("updates_per_step", self.updates_per_step),
            // No local actors is a run whose actors are all on other hosts, or (an ext: env)
            // one actor per server found at the start.
            (
                "actors.count",
                self.actors
                    .count
                    .max((served || !self.transport.listen.is_empty()) as usize),
            ),
            ("actors.envs_per_actor", self.actors.envs_per_actor),
            ("actors.flush_rows", self.actors.flush_rows),
        ];
        for (key, v) in positive {
            if v == 0 {
                return Err(invalid(key, "must be positive"));
            }
        }
        for (key, v) in [
            ("actors.noise_base", self.actors.noise_base),
            ("actors.noise_alpha", self.actors.noise_alpha),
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
        self.persistence
            .validate()
            .map_err(|e| invalid("persistence", e.to_string()))?;
        let rl = &self.rate_limiter;
        let burst = (self.actors.flush_rows as f64 * rl.samples_per_insert)
            .max(self.learner.batch_size as f64);
        if rl.samples_per_insert > 0.0 && rl.tolerance < burst {
            return Err(invalid(
                "rate_limiter.tolerance",
                format!(
                    "must cover one actor batch (actors.flush_rows × samples_per_insert = {burst}), or inserts could stall"
                ),
            ));
        }
        self.transport
            .validate()
            .map_err(|(key, e)| invalid(key, e))?;
        if self.transport.max_actors < self.actors.count {
            return Err(invalid(
                "transport.max_actors",
                format!("must be at least actors.count ({})", self.actors.count),
            ));
        }
        Ok(())
    }
}

/// The name of the preset `env_id` takes (`None`: the thesis defaults alone).
pub fn preset_name(env_id: &str) -> Option<&'static str> {
    if apex_actor::ext_env::served_name(env_id).is_some() {
        return Some("ext");
    }
    PRESETS
        .iter()
        .find(|(id, _)| *id == env_id)
        .map(|(id, _)| *id)
}

fn preset_table(env_id: &str) -> Result<toml::Table, ConfigError> {
    let mut table = toml::Table::new();
    let layers: &[&str] = match preset_name(env_id) {
        Some("ext") => &[EXT],
        Some(id) => PRESETS
            .iter()
            .find(|(p, _)| *p == id)
            .map_or(&[], |(_, l)| l),
        None => &[],
    };
    for layer in layers {
        let name = preset_name(env_id).unwrap_or_default();
        merge(
            &mut table,
            parse_table(layer, &format!("the {name} preset"))?,
        );
    }
    table.insert("env_id".into(), toml::Value::String(env_id.to_string()));
    Ok(table)
}

/// Builds a run's config: the preset of the env (`env`, else the file's `env_id`, else
/// Pendulum-v1) on the thesis defaults, the `file` on top, then `flags`, in `mode`. A key of
/// the file that `mode` does not read is refused where `mode` has its own name for it (unless
/// the file sets that too) in a distributed run, and warned about otherwise.
pub fn resolve(
    env: Option<&str>,
    file: Option<&Path>,
    mode: Mode,
    flags: impl FnOnce(&mut TrainConfig),
) -> Result<TrainConfig, ConfigError> {
    let layer = file.map(read_table).transpose()?.unwrap_or_default();
    let origin = file.map_or("the flags".to_string(), |p| p.display().to_string());
    // The file alone first, so an unknown key names the file it is in.
    TrainConfig::from_table(layer.clone(), &origin)?;
    let file_env = layer.get("env_id").and_then(|v| v.as_str());
    let env_id = env.or(file_env).unwrap_or("Pendulum-v1").to_string();
    let mut table = preset_table(&env_id)?;
    check_mode_keys(&layer, mode, &origin)?;
    merge(&mut table, layer);
    let mut cfg = TrainConfig::from_table(table, &origin)?;
    tracing::info!(
        env = %env_id,
        preset = preset_name(&env_id).unwrap_or("none (the thesis defaults)"),
        config = file.map_or("none".into(), |p| p.display().to_string()),
        "the run's config: the preset, the config file on it, the flags on top"
    );
    cfg.learner.env_id = env_id;
    cfg.mode = mode;
    flags(&mut cfg);
    cfg.validate()?;
    Ok(cfg)
}

/// A file that sets a key only the single-process mode reads, and not the distributed mode's
/// name for it, meant it for this run: a distributed run refuses it, naming the key to set
/// (setting both serves both modes). A single-process run warns about the distributed
/// mode's keys the same way (a file shared by both modes sets them).
fn check_mode_keys(layer: &toml::Table, mode: Mode, origin: &str) -> Result<(), ConfigError> {
    for &(single, apex) in SINGLE_ONLY {
        match mode {
            Mode::Apex if sets(layer, single) && !sets(layer, apex) => {
                return Err(ConfigError::Parse {
                    path: origin.to_string(),
                    reason: format!(
                        "`{single}` is read by the single-process mode (--no-apex) only; the distributed mode reads `{apex}`"
                    ),
                });
            }
            Mode::Single if sets(layer, apex) && !sets(layer, single) => tracing::warn!(
                file = origin,
                "`{apex}` is read by the distributed mode only; the single-process mode reads `{single}`"
            ),
            _ => {}
        }
    }
    if mode == Mode::Single {
        for key in APEX_ONLY.iter().filter(|k| sets(layer, k)) {
            tracing::warn!(
                file = origin,
                "`{key}` is read by the distributed mode only"
            );
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_parse_and_validate() {
        for (id, _) in PRESETS {
            let cfg = TrainConfig::preset(id).unwrap();
            assert_eq!(cfg.learner.env_id, *id);
            cfg.validate().unwrap();
        }
        TrainConfig::default().validate().unwrap();
        let hopper = TrainConfig::preset("Hopper-v5").unwrap();
        assert_eq!(
            (hopper.learner.actor.units, hopper.learner.ofenet.layers),
            (256, 6)
        );
        let cheetah = TrainConfig::preset("HalfCheetah-v5").unwrap();
        assert_eq!(cheetah.learner.ofenet.layers, 8);
        let swimmer = TrainConfig::preset("Swimmer-v5").unwrap();
        assert_eq!(swimmer.learner.actor.units, 2048);
    }

    #[test]
    fn unknown_keys_are_errors_that_name_the_key() {
        let err = TrainConfig::from_toml("batch_sise = 3", "run.toml").unwrap_err();
        assert!(err.to_string().contains("batch_sise"), "{err}");
        let err = TrainConfig::from_toml("[actor]\nunits = 3\nwidth = 2", "run.toml").unwrap_err();
        assert!(err.to_string().contains("width"), "{err}");
        let err = TrainConfig::from_toml("[actors]\ncont = 3", "run.toml").unwrap_err();
        assert!(err.to_string().contains("cont"), "{err}");
        let err = TrainConfig::from_toml("batch_size = -1", "run.toml").unwrap_err();
        assert!(err.to_string().contains("batch_size"), "{err}");
    }

    #[test]
    fn a_file_layers_on_the_preset_and_flags_on_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("run.toml");
        std::fs::write(&file, "batch_size = 64\n[actor]\nunits = 32\n").unwrap();
        let cfg = resolve(None, Some(&file), Mode::Single, |c| c.learner.seed = 9).unwrap();
        let preset = TrainConfig::preset("Pendulum-v1").unwrap();
        assert_eq!(cfg.learner.batch_size, 64);
        assert_eq!(cfg.learner.actor.units, 32);
        // The rest of the preset stays: its other actor keys, its schedule.
        assert_eq!(cfg.learner.actor.layers, preset.learner.actor.layers);
        assert_eq!(cfg.learner.total_steps, preset.learner.total_steps);
        assert_eq!((cfg.learner.seed, cfg.mode), (9, Mode::Single));
        // The file's env picks the preset.
        std::fs::write(&file, "env_id = \"Hopper-v5\"\n").unwrap();
        let hopper = resolve(None, Some(&file), Mode::Apex, |_| {}).unwrap();
        assert_eq!(hopper.learner.ofenet.layers, 6);
    }

    #[test]
    fn a_key_the_mode_does_not_read_names_the_one_it_does() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("run.toml");
        std::fs::write(&file, "replay_capacity = 5000\n").unwrap();
        let err = resolve(None, Some(&file), Mode::Apex, |_| {}).unwrap_err();
        let err = err.to_string();
        assert!(
            err.contains("replay_capacity") && err.contains("prioritized.capacity"),
            "{err}"
        );
        let single = resolve(None, Some(&file), Mode::Single, |_| {}).unwrap();
        assert_eq!(single.replay_capacity, 5000);
        // A file for both modes names both keys.
        std::fs::write(
            &file,
            "random_steps = 500\n[rate_limiter]\nmin_size = 500\n",
        )
        .unwrap();
        for mode in [Mode::Apex, Mode::Single] {
            let cfg = resolve(None, Some(&file), mode, |_| {}).unwrap();
            assert_eq!((cfg.random_steps, cfg.rate_limiter.min_size), (500, 500));
        }
    }

    #[test]
    fn round_trips_through_toml_with_its_mode() {
        let mut cfg = TrainConfig::preset("Pendulum-v1").unwrap();
        cfg.mode = Mode::Single;
        assert_eq!(TrainConfig::from_toml(&cfg.to_toml(), "x").unwrap(), cfg);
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
            aux_target_dims: None,
        });
        let mut cfg = TrainConfig::default();
        cfg.apply_env_defaults(apex_envs::Env::aux_target_dims(&env));
        assert_eq!(cfg.learner.ofenet.target_dims, vec![0, 1]);
        cfg.learner.ofenet.target_dims = vec![3];
        cfg.apply_env_defaults(apex_envs::Env::aux_target_dims(&env));
        assert_eq!(cfg.learner.ofenet.target_dims, vec![3]);
        let mut pendulum = TrainConfig::preset("Pendulum-v1").unwrap();
        pendulum.apply_env_defaults(apex_envs::make("Pendulum-v1").unwrap().aux_target_dims());
        assert!(pendulum.learner.ofenet.target_dims.is_empty());
    }

    /// Dotted paths of every float in `t`.
    fn float_keys(t: &toml::Table, prefix: &str, out: &mut Vec<String>) {
        for (k, v) in t {
            match v {
                toml::Value::Float(_) => out.push(format!("{prefix}{k}")),
                toml::Value::Table(sub) => float_keys(sub, &format!("{prefix}{k}."), out),
                _ => {}
            }
        }
    }

    fn set(t: &mut toml::Table, key: &str, v: toml::Value) {
        match key.split_once('.') {
            None => {
                t.insert(key.into(), v);
            }
            Some((head, rest)) => match t.get_mut(head) {
                Some(toml::Value::Table(sub)) => set(sub, rest, v),
                _ => unreachable!("{key} is a path of the table"),
            },
        }
    }

    #[test]
    fn no_float_key_takes_nan_or_an_infinity() {
        let base = toml::Table::try_from(TrainConfig::default()).unwrap();
        let mut keys = Vec::new();
        float_keys(&base, "", &mut keys);
        assert!(keys.len() > 15, "{keys:?}");
        let mut accepted = Vec::new();
        for key in &keys {
            for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
                let mut t = base.clone();
                set(&mut t, key, toml::Value::Float(bad));
                let leaf = key.rsplit('.').next().unwrap_or(key);
                match TrainConfig::from_table(t, "x.toml").and_then(|c| c.validate()) {
                    Ok(()) => accepted.push(format!("{key} = {bad}")),
                    Err(e) => assert!(e.to_string().contains(leaf), "{key} = {bad}: {e}"),
                }
            }
        }
        assert!(accepted.is_empty(), "accepted: {accepted:?}");
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(300))]

        /// Any text is a config or an error that names the file; never a panic.
        #[test]
        fn any_text_is_a_config_or_an_error_naming_the_file(text in "\\PC{0,200}") {
            if let Err(e) = TrainConfig::from_toml(&text, "fuzz.toml").and_then(|c| c.validate().map(|()| c)) {
                proptest::prop_assert!(!e.to_string().is_empty());
            }
        }

        /// The full default config with one line spoiled: read or refused, naming the file or
        /// the key, and validated without a panic.
        #[test]
        fn a_spoiled_line_of_the_default_config_is_named(
            line in proptest::prelude::any::<usize>(),
            junk in "[-a-z0-9.=\\[\\]\" ]{0,12}",
        ) {
            let text = TrainConfig::default().to_toml();
            let mut lines: Vec<&str> = text.lines().collect();
            let i = line % lines.len();
            lines[i] = &junk;
            let spoiled = lines.join("\n");
            match TrainConfig::from_toml(&spoiled, "fuzz.toml") {
                Ok(c) => {
                    if let Err(e) = c.validate() {
                        proptest::prop_assert!(e.to_string().contains("config key"), "{}", e);
                    }
                }
                Err(e) => proptest::prop_assert!(e.to_string().contains("fuzz.toml"), "{}", e),
            }
        }
    }
}
