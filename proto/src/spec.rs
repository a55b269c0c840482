use crate::BoxSpace;
use serde::{Deserialize, Serialize};

/// What every process of a run must agree on about the environment: written into the run
/// directory and each checkpoint, checked when weights or transitions are loaded.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunSpec {
    /// gymnasium id, e.g. `Pendulum-v1`.
    pub env_id: String,
    pub observation_space: BoxSpace,
    pub action_space: BoxSpace,
    /// Steps after which an episode is truncated (gymnasium's `TimeLimit`).
    pub max_episode_steps: usize,
    /// The observation dims OFENet predicts, where a served env names them (`None`: all, or
    /// what a built-in env's `aux_target_dims` says): its learner may have no copy of the env.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub aux_target_dims: Option<Vec<usize>>,
}

impl RunSpec {
    pub fn obs_dim(&self) -> usize {
        self.observation_space.dim()
    }

    pub fn act_dim(&self) -> usize {
        self.action_space.dim()
    }

    /// FNV-1a of the spec's JSON: what [`crate::wire::Hello`] carries, so a process started
    /// for another env (or other bounds) is refused before it sends a transition.
    pub fn hash(&self) -> u64 {
        crate::fnv1a(serde_json::to_string(self).unwrap_or_default().as_bytes())
    }

    /// Rejects a spec no env could have: what a hand-edited or damaged `spec.json` (or a join
    /// answer from a broken replay) would otherwise feed to the networks as their sizes.
    pub fn validate(&self) -> Result<(), SpecError> {
        let err = |field: String, reason: String| Err(SpecError { field, reason });
        if self.env_id.trim().is_empty() {
            return err("env_id".into(), "is empty".into());
        }
        if self.max_episode_steps == 0 {
            return err("max_episode_steps".into(), "must be positive".into());
        }
        check_space("observation_space", &self.observation_space)?;
        check_space("action_space", &self.action_space)?;
        if let Some(&d) = self
            .aux_target_dims
            .iter()
            .flatten()
            .find(|&&d| d >= self.obs_dim())
        {
            return err(
                "aux_target_dims".into(),
                format!("names dim {d} of a {}-dim observation", self.obs_dim()),
            );
        }
        // The actor squashes into the action bounds: a finite interval, whose width is finite
        // too (it scales tanh's output).
        let a = &self.action_space;
        for (i, (&l, &h)) in a.low.iter().zip(&a.high).enumerate() {
            if !(l < h && (h - l).is_finite()) {
                return err(
                    format!("action_space[{i}]"),
                    format!("[{l}, {h}] is not a finite interval"),
                );
            }
        }
        Ok(())
    }
}

/// A space with dimensions, bounds of one length, and low ≤ high in each.
fn check_space(name: &str, space: &BoxSpace) -> Result<(), SpecError> {
    let err = |field: String, reason: String| Err(SpecError { field, reason });
    let (low, high) = (&space.low, &space.high);
    if low.is_empty() {
        return err(format!("{name}.low"), "has no dimensions".into());
    }
    if low.len() != high.len() {
        return err(
            name.into(),
            format!("low has {} dims, high {}", low.len(), high.len()),
        );
    }
    match low.iter().zip(high).position(|(l, h)| l > h) {
        Some(i) => err(
            format!("{name}[{i}]"),
            format!("low {} is above high {}", low[i], high[i]),
        ),
        None => Ok(()),
    }
}

/// Why a [`RunSpec`] is refused: the field and what is wrong with it.
#[derive(Debug, thiserror::Error, PartialEq)]
#[error("{field} {reason}")]
pub struct SpecError {
    pub field: String,
    pub reason: String,
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn round_trips_through_json() {
        let spec = RunSpec {
            env_id: "Pendulum-v1".into(),
            observation_space: BoxSpace::uniform(3, -8.0, 8.0),
            action_space: BoxSpace::uniform(1, -2.0, 2.0),
            max_episode_steps: 200,
            aux_target_dims: None,
        };
        let text = serde_json::to_string(&spec).unwrap();
        let back: RunSpec = serde_json::from_str(&text).unwrap();
        assert_eq!(back, spec);
        assert_eq!((back.obs_dim(), back.act_dim()), (3, 1));
    }

    fn pendulum() -> RunSpec {
        RunSpec {
            env_id: "Pendulum-v1".into(),
            observation_space: BoxSpace::uniform(3, -8.0, 8.0),
            action_space: BoxSpace::uniform(1, -2.0, 2.0),
            max_episode_steps: 200,
            aux_target_dims: None,
        }
    }

    /// What each file of the kept corpus (`proto/corpus/spec/`) must be refused for.
    const CORPUS: &[(&str, &str)] = &[
        ("action-beyond-f32", "action_space[0]"),
        ("action-empty-interval", "action_space[0]"),
        ("action-no-dims", "action_space.low"),
        ("action-unbounded", "action_space[0]"),
        ("bound-nan", "NaN"),
        ("cut-short", "EOF"),
        ("empty", "EOF"),
        ("env-id-empty", "env_id"),
        ("episode-steps-negative", "-5"),
        ("episode-steps-not-an-integer", "floating point"),
        ("episode-steps-zero", "max_episode_steps"),
        ("field-missing", "action_space"),
        ("field-unknown", "reward_range"),
        ("obs-bounds-lengths-differ", "observation_space"),
        ("obs-low-above-high", "observation_space[1]"),
        ("obs-no-dims", "observation_space.low"),
    ];

    fn read(text: &str) -> Result<crate::RunDir, crate::RunDirError> {
        crate::RunDir::from_texts(std::path::Path::new("run"), "", text)
    }

    #[test]
    fn every_spec_of_the_corpus_is_refused_naming_the_file_and_the_field() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("corpus/spec");
        let mut names: Vec<String> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .map(|p| p.file_stem().unwrap().to_string_lossy().into_owned())
            .collect();
        names.sort();
        let listed: Vec<&str> = CORPUS.iter().map(|(n, _)| *n).collect();
        assert_eq!(
            names, listed,
            "every corpus file says what it must be refused for"
        );
        for (name, needle) in CORPUS {
            let text = std::fs::read_to_string(dir.join(format!("{name}.json"))).unwrap();
            let err = read(&text)
                .err()
                .unwrap_or_else(|| panic!("{name} accepted"));
            let err = err.to_string();
            assert!(
                err.contains("spec.json") && err.contains(needle),
                "{name}: {err}"
            );
        }
        read(&serde_json::to_string(&pendulum()).unwrap()).unwrap();
        let mut wide = pendulum();
        wide.action_space = BoxSpace::uniform(1, -3e38, 3e38);
        let err = wide.validate().unwrap_err();
        assert_eq!(err.field, "action_space[0]", "{err}");
    }

    fn bound() -> impl Strategy<Value = f32> {
        prop_oneof![
            any::<f32>().prop_filter("JSON has no NaN", |x| !x.is_nan()),
            Just(f32::INFINITY),
            Just(f32::NEG_INFINITY),
            -3.0f32..3.0,
        ]
    }

    fn space() -> impl Strategy<Value = BoxSpace> {
        (
            proptest::collection::vec(bound(), 0..4),
            proptest::collection::vec(bound(), 0..4),
        )
            .prop_map(|(low, high)| BoxSpace { low, high })
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(400))]

        /// What validates is a spec the networks can be built for and act in.
        #[test]
        fn a_valid_spec_has_dims_and_ordered_bounds_and_finite_actions(
            obs in space(), action in space(), steps in 0usize..3,
        ) {
            let spec = RunSpec {
                env_id: "X-v0".into(),
                observation_space: obs,
                action_space: action,
                max_episode_steps: steps,
                aux_target_dims: None,
            };
            if spec.validate().is_ok() {
                let a = &spec.action_space;
                prop_assert!(spec.obs_dim() > 0 && spec.act_dim() > 0 && steps > 0);
                prop_assert!(a.low.iter().zip(&a.high).all(|(l, h)| l < h && (h - l).is_finite()));
                let o = &spec.observation_space;
                prop_assert!(o.low.len() == o.high.len() && o.low.iter().zip(&o.high).all(|(l, h)| l <= h));
                // And it survives its own file.
                let back = read(&serde_json::to_string(&spec).unwrap()).unwrap();
                prop_assert_eq!(back.spec, spec);
            }
        }

        /// A spoiled `spec.json` (a byte changed, cut short or grown) is read or refused
        /// naming the file; never a panic.
        #[test]
        fn a_spoiled_spec_file_is_named(at in any::<usize>(), byte in any::<u8>(), how in 0..3u8) {
            let mut text = serde_json::to_vec(&pendulum()).unwrap();
            let i = at % text.len();
            match how {
                0 => text[i] = byte,
                1 => text.truncate(i),
                _ => text.insert(i, byte),
            }
            let text = String::from_utf8_lossy(&text);
            match read(&text) {
                Ok(run) => prop_assert!(run.spec.validate().is_ok()),
                Err(e) => prop_assert!(e.to_string().contains("spec.json"), "{}", e),
            }
        }
    }
}
