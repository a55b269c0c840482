//! gymnasium ids to constructors. Every env comes wrapped in [`TimeLimit`], as `gymnasium.make`
//! does. The catalogue lists every id this project knows, with its dims, also where this build
//! or machine cannot run it.

use crate::rapier::{Placement, Runner};
use crate::{Env, EnvError, MountainCarContinuous, Pendulum, TimeLimit};

/// What an env needs to run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Backend {
    /// Plain equations.
    Classic,
    /// Real MuJoCo: the `mujoco` cargo feature and `scripts/setup-mujoco`.
    Mujoco,
    /// rapier, pure Rust.
    Rapier,
}

/// One registered env: its id, dims and time limit (known without building it), and how to
/// build it.
pub struct Entry {
    pub id: &'static str,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub max_episode_steps: usize,
    pub backend: Backend,
    make: fn() -> Result<Box<dyn Env>, EnvError>,
}

fn boxed<E: Env + 'static>(env: E) -> Result<Box<dyn Env>, EnvError> {
    Ok(Box::new(TimeLimit::new(env)))
}

#[cfg(feature = "mujoco")]
fn mujoco<T: crate::mujoco::Task>() -> Result<Box<dyn Env>, EnvError> {
    boxed(crate::mujoco::MujocoEnv::<T>::new()?)
}

#[cfg(not(feature = "mujoco"))]
fn mujoco_left_out(id: &str) -> Result<Box<dyn Env>, EnvError> {
    Err(EnvError::Unavailable {
        id: id.to_string(),
        reason: "this build leaves MuJoCo out; `scripts/setup-mujoco` installs it and \
                 `--features mujoco` builds with it (`scripts/apex` does both)"
            .into(),
    })
}

macro_rules! mujoco_entry {
    ($id:literal, $task:ident, $obs:literal, $act:literal) => {
        Entry {
            id: $id,
            obs_dim: $obs,
            act_dim: $act,
            max_episode_steps: 1000,
            backend: Backend::Mujoco,
            #[cfg(feature = "mujoco")]
            make: mujoco::<crate::mujoco::$task>,
            #[cfg(not(feature = "mujoco"))]
            make: || mujoco_left_out($id),
        }
    };
}

pub const ENTRIES: &[Entry] = &[
    Entry {
        id: "Pendulum-v1",
        obs_dim: 3,
        act_dim: 1,
        max_episode_steps: 200,
        backend: Backend::Classic,
        make: || boxed(Pendulum::new()),
    },
    Entry {
        id: "MountainCarContinuous-v0",
        obs_dim: 2,
        act_dim: 1,
        max_episode_steps: 999,
        backend: Backend::Classic,
        make: || boxed(MountainCarContinuous::new()),
    },
    Entry {
        id: "RapierRunner-v0",
        obs_dim: 17,
        act_dim: 6,
        max_episode_steps: 1000,
        backend: Backend::Rapier,
        make: || boxed(Runner::new()),
    },
    Entry {
        id: "RapierPlacement-v0",
        obs_dim: 25,
        act_dim: 5,
        max_episode_steps: 200,
        backend: Backend::Rapier,
        make: || boxed(Placement::new()),
    },
    mujoco_entry!("HalfCheetah-v5", HalfCheetah, 17, 6),
    mujoco_entry!("Hopper-v5", Hopper, 11, 3),
    mujoco_entry!("Walker2d-v5", Walker2d, 17, 6),
    mujoco_entry!("Ant-v5", Ant, 105, 8),
    mujoco_entry!("Humanoid-v5", Humanoid, 348, 17),
];

impl Entry {
    pub fn make(&self) -> Result<Box<dyn Env>, EnvError> {
        (self.make)()
    }
}

/// Every registered id.
pub fn ids() -> Vec<&'static str> {
    ENTRIES.iter().map(|e| e.id).collect()
}

/// Builds the env registered under `id`.
pub fn make(id: &str) -> Result<Box<dyn Env>, EnvError> {
    ENTRIES
        .iter()
        .find(|e| e.id == id)
        .ok_or_else(|| EnvError::UnknownId {
            id: id.to_string(),
            available: ids().join(", "),
        })?
        .make()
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
    }

    #[test]
    fn every_buildable_entry_has_the_dims_it_lists() {
        for e in ENTRIES {
            match e.make() {
                Ok(env) => {
                    let s = env.spec();
                    // What spec.json will hold must be readable back by every process.
                    s.validate().unwrap_or_else(|err| panic!("{}: {err}", e.id));
                    assert_eq!(
                        (
                            s.env_id.as_str(),
                            s.obs_dim(),
                            s.act_dim(),
                            s.max_episode_steps
                        ),
                        (e.id, e.obs_dim, e.act_dim, e.max_episode_steps)
                    );
                }
                // Only MuJoCo may be missing, and it must say how to install it.
                Err(err) => {
                    assert_eq!(e.backend, Backend::Mujoco, "{err}");
                    assert!(err.to_string().contains("scripts/setup-mujoco"), "{err}");
                }
            }
        }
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
