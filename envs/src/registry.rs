//! gymnasium ids to constructors. Every env comes wrapped in [`TimeLimit`], as `gymnasium.make`
//! does.

use crate::{Env, EnvError, MountainCarContinuous, Pendulum, TimeLimit};
use apex_proto::RunSpec;

struct Entry {
    id: &'static str,
    make: fn() -> Box<dyn Env>,
}

const ENTRIES: &[Entry] = &[
    Entry {
        id: "Pendulum-v1",
        make: || Box::new(TimeLimit::new(Pendulum::new())),
    },
    Entry {
        id: "MountainCarContinuous-v0",
        make: || Box::new(TimeLimit::new(MountainCarContinuous::new())),
    },
];

/// Every registered id.
pub fn ids() -> Vec<&'static str> {
    ENTRIES.iter().map(|e| e.id).collect()
}

/// Builds the env registered under `id`.
pub fn make(id: &str) -> Result<Box<dyn Env>, EnvError> {
    ENTRIES
        .iter()
        .find(|e| e.id == id)
        .map(|e| (e.make)())
        .ok_or_else(|| EnvError::UnknownId { id: id.to_string() })
}

/// The specs of every env that can be built on this machine.
pub fn available() -> Vec<RunSpec> {
    ENTRIES.iter().map(|e| (e.make)().spec().clone()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_build_with_their_time_limits() {
        let p = make("Pendulum-v1").unwrap();
        assert_eq!((p.spec().obs_dim(), p.spec().act_dim()), (3, 1));
        assert_eq!(p.spec().max_episode_steps, 200);
        let m = make("MountainCarContinuous-v0").unwrap();
        assert_eq!(m.spec().max_episode_steps, 999);
        assert_eq!(available().len(), ids().len());
    }

    #[test]
    fn unknown_id_names_itself_and_the_choices() {
        let err = make("Pendulum-v9").err().unwrap();
        let text = err.to_string();
        assert!(
            text.contains("Pendulum-v9") && text.contains("Pendulum-v1"),
            "{text}"
        );
    }

    #[test]
    fn pendulum_truncates_at_200() {
        let mut env = make("Pendulum-v1").unwrap();
        let mut obs = [0.0f32; 3];
        env.reset(Some(3), &mut obs).unwrap();
        for t in 1..=200 {
            let out = env.step(&[0.0], &mut obs).unwrap();
            assert_eq!(out.truncated, t == 200, "step {t}");
        }
    }
}
