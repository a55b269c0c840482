//! Continuous-control tasks in pure Rust on rapier (no native library): [`Runner`], a planar
//! HalfCheetah-like runner on rapier2d, and [`Placement`], bringing a grasped block down onto an
//! irregular tower on rapier3d (the thesis' stacking task, chapter 6). Both are seeded and
//! deterministic: the same seed and actions give bit-identical trajectories on one machine.

mod placement;
mod runner;

pub use placement::Placement;
pub use runner::Runner;

use crate::EnvError;
use crate::env::check_step;
use apex_proto::RunSpec;

/// The checks of every step: a valid action, an observation buffer of the right size, and an
/// episode started by `reset`.
fn check<'w, W>(
    spec: &RunSpec,
    world: &'w mut Option<W>,
    action: &[f32],
    obs: &[f32],
) -> Result<&'w mut W, EnvError> {
    check_step(spec, action, obs)?;
    world
        .as_mut()
        .ok_or_else(|| EnvError::NotReset(spec.env_id.clone()))
}

mod noise {
    use rand::Rng;
    use rand::rngs::StdRng;
    use rand_distr::StandardNormal;

    /// `U(-scale, scale)`
    pub fn uniform(rng: &mut StdRng, scale: f32) -> f32 {
        rng.random_range(-scale..scale)
    }

    /// `N(0, 1)`
    pub fn normal(rng: &mut StdRng) -> f32 {
        rng.sample(StandardNormal)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Env, TimeLimit};
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};

    /// Observation, reward and flag bits of `steps` random-action steps with auto-reset.
    fn trajectory(mut env: impl Env, seed: u64, steps: usize) -> Vec<u32> {
        let spec = env.spec().clone();
        let mut obs = vec![0.0f32; spec.obs_dim()];
        let mut rng = StdRng::seed_from_u64(seed);
        env.reset(Some(seed), &mut obs).unwrap();
        let mut bits: Vec<u32> = obs.iter().map(|o| o.to_bits()).collect();
        for _ in 0..steps {
            let a: Vec<f32> = (0..spec.act_dim())
                .map(|_| rng.random_range(-1.0..1.0))
                .collect();
            let out = env.step(&a, &mut obs).unwrap();
            assert!(obs.iter().all(|o| o.is_finite()), "{obs:?}");
            bits.extend(obs.iter().map(|o| o.to_bits()));
            bits.push(out.reward.to_bits() as u32);
            bits.push(u32::from(out.terminated) << 1 | u32::from(out.truncated));
            if out.terminated || out.truncated {
                env.reset(None, &mut obs).unwrap();
            }
        }
        bits
    }

    #[test]
    fn same_seed_same_actions_give_identical_trajectories() {
        let runner = |s| trajectory(TimeLimit::new(Runner::new()), s, 1200);
        assert_eq!(runner(3), runner(3));
        assert_ne!(runner(3)[..17], runner(4)[..17]);
        let placement = |s| trajectory(TimeLimit::new(Placement::new()), s, 600);
        assert_eq!(placement(3), placement(3));
        assert_ne!(placement(3)[..25], placement(4)[..25]);
    }

    #[test]
    fn bad_actions_are_errors_and_step_needs_reset() {
        let envs: [Box<dyn Env>; 2] = [Box::new(Runner::new()), Box::new(Placement::new())];
        for mut env in envs {
            let spec = env.spec().clone();
            let mut obs = vec![0.0f32; spec.obs_dim()];
            let good = vec![0.0f32; spec.act_dim()];
            assert!(matches!(
                env.step(&good, &mut obs),
                Err(EnvError::NotReset(_))
            ));
            env.reset(Some(0), &mut obs).unwrap();
            assert!(matches!(
                env.step(&good[1..], &mut obs),
                Err(EnvError::BadAction { .. })
            ));
            let mut nan = good.clone();
            nan[0] = f32::NAN;
            assert!(matches!(
                env.step(&nan, &mut obs),
                Err(EnvError::BadAction { .. })
            ));
            assert!(matches!(
                env.step(&good, &mut obs[1..]),
                Err(EnvError::BadObsBuffer { .. })
            ));
            env.step(&good, &mut obs).unwrap();
        }
    }

    #[test]
    fn the_runner_stands_still_without_torque_and_moves_with_it() {
        let mut env = Runner::new();
        let mut obs = [0.0f32; 17];
        env.reset(Some(1), &mut obs).unwrap();
        for _ in 0..200 {
            env.step(&[0.0; 6], &mut obs).unwrap();
        }
        // At rest on its feet: torso between the ground and its start height, barely moving.
        assert!((0.2..0.8).contains(&obs[0]), "torso height {}", obs[0]);
        assert!(obs[8].abs() < 0.05, "forward velocity {}", obs[8]);
        // Bang-bang torques make it move (and the reward's terms add up).
        let mut moved = 0.0;
        for t in 0..200 {
            let a = if (t / 5) % 2 == 0 {
                [1.0; 6]
            } else {
                [-1.0; 6]
            };
            let out = env.step(&a, &mut obs).unwrap();
            let terms: f64 = env.reward_terms().iter().map(|t| t.value).sum();
            assert!((out.reward - terms).abs() < 1e-9);
            moved += env.reward_terms()[0].value.abs() * 0.05;
        }
        assert!(moved > 0.5, "moved {moved} m");
    }

    /// Moves the block onto its target and releases it there: the task can be solved, and
    /// the outcome says so; dropping it from high above a corner of the tower fails.
    #[test]
    fn a_careful_placement_succeeds_and_a_careless_drop_fails() {
        let episode = |seed: u64, careful: bool| -> f64 {
            let mut env = TimeLimit::new(Placement::new());
            let mut obs = [0.0f32; 25];
            env.reset(Some(seed), &mut obs).unwrap();
            for _ in 0..200 {
                let offset = [obs[0], obs[1], obs[2]];
                let near = offset.iter().map(|d| d * d).sum::<f32>().sqrt() < 0.004;
                let mut a = [0.0f32; 5];
                if careful {
                    for i in 0..3 {
                        a[i] = (-offset[i] / (0.3 * 0.05)).clamp(-1.0, 1.0);
                    }
                    a[4] = if near { 1.0 } else { -1.0 };
                } else {
                    // Off to one side, then let go.
                    a = [1.0, 1.0, 0.5, 0.0, if obs[0] > 0.3 { 1.0 } else { -1.0 }];
                }
                let out = env.step(&a, &mut obs).unwrap();
                if out.terminated || out.truncated {
                    return env.reward_terms()[2].value;
                }
            }
            0.0
        };
        let careful: Vec<f64> = (0..8).map(|s| episode(s, true)).collect();
        let successes = careful.iter().filter(|&&o| o == 10.0).count();
        assert!(successes >= 6, "outcomes {careful:?}");
        let careless: Vec<f64> = (0..4).map(|s| episode(s, false)).collect();
        assert!(careless.iter().all(|&o| o == -5.0), "outcomes {careless:?}");
    }
}
