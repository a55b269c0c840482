//! Classic control, written from gymnasium 1.x's source equations (`pendulum.py`,
//! `continuous_mountain_car.py`), including where NumPy's dtypes round.

use crate::env::{check_step, rng_from, start_reset};
use crate::{Env, EnvError, Outcome};
use apex_proto::{BoxSpace, RunSpec};
use rand::Rng;
use rand::rngs::StdRng;
use std::f64::consts::PI;

/// Pendulum-v1: swing a frictionless pendulum up and hold it.
///
/// - observation `[cos θ, sin θ, θ̇]`, bounds `[-1, -1, -8]..[1, 1, 8]`
/// - action: torque in `[-2, 2]`, clipped
/// - reward `-(norm(θ)² + 0.1 θ̇² + 0.001 u²)`; never terminates; 200-step time limit
/// - reset: `θ ~ U(-π, π)`, `θ̇ ~ U(-1, 1)`
pub struct Pendulum {
    spec: RunSpec,
    rng: StdRng,
    /// `[θ, θ̇]`, float64 as in gymnasium.
    state: Option<[f64; 2]>,
}

impl Pendulum {
    pub const MAX_SPEED: f64 = 8.0;
    pub const MAX_TORQUE: f32 = 2.0;
    pub const DT: f64 = 0.05;
    pub const G: f64 = 10.0;
    pub const M: f64 = 1.0;
    pub const L: f64 = 1.0;

    pub fn new() -> Self {
        Self {
            spec: RunSpec {
                env_id: "Pendulum-v1".into(),
                observation_space: BoxSpace {
                    low: vec![-1.0, -1.0, -8.0],
                    high: vec![1.0, 1.0, 8.0],
                },
                action_space: BoxSpace::uniform(1, -2.0, 2.0),
                max_episode_steps: 200,
                aux_target_dims: None,
            },
            rng: rng_from(None),
            state: None,
        }
    }

    /// Sets `[θ, θ̇]` directly (tests, replaying a recorded state).
    pub fn set_state(&mut self, theta: f64, theta_dot: f64) {
        self.state = Some([theta, theta_dot]);
    }

    pub fn state(&self) -> Option<[f64; 2]> {
        self.state
    }

    fn write_obs(&self, obs: &mut [f32]) {
        let [th, thdot] = self.state.unwrap_or_default();
        obs[0] = th.cos() as f32;
        obs[1] = th.sin() as f32;
        obs[2] = thdot as f32;
    }
}

impl Default for Pendulum {
    fn default() -> Self {
        Self::new()
    }
}

/// gymnasium's `angle_normalize`: Python's `%` takes the divisor's sign.
pub fn angle_normalize(x: f64) -> f64 {
    (x + PI).rem_euclid(2.0 * PI) - PI
}

impl Env for Pendulum {
    fn spec(&self) -> &RunSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]) -> Result<(), EnvError> {
        start_reset(&self.spec, &mut self.rng, seed, obs)?;
        let th = self.rng.random_range(-PI..PI);
        let thdot = self.rng.random_range(-1.0..1.0);
        self.state = Some([th, thdot]);
        self.write_obs(obs);
        Ok(())
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<Outcome, EnvError> {
        check_step(&self.spec, action, obs)?;
        let [th, thdot] = self
            .state
            .ok_or_else(|| EnvError::NotReset(self.spec.env_id.clone()))?;
        // `u` stays float32 until it meets float64 state, as in NumPy.
        let u = action[0].clamp(-Self::MAX_TORQUE, Self::MAX_TORQUE);
        let costs =
            angle_normalize(th).powi(2) + 0.1 * thdot * thdot + f64::from(0.001f32 * (u * u));
        let u = f64::from(u);
        let newthdot = (thdot
            + (3.0 * Self::G / (2.0 * Self::L) * th.sin()
                + 3.0 / (Self::M * Self::L * Self::L) * u)
                * Self::DT)
            .clamp(-Self::MAX_SPEED, Self::MAX_SPEED);
        let newth = th + newthdot * Self::DT;
        self.state = Some([newth, newthdot]);
        self.write_obs(obs);
        Ok(Outcome {
            reward: -costs,
            terminated: false,
            truncated: false,
        })
    }
}

/// MountainCarContinuous-v0: drive an underpowered car up the right hill.
///
/// - observation `[position, velocity]`, bounds `[-1.2, -0.07]..[0.6, 0.07]`
/// - action: force in `[-1, 1]`, clipped for the dynamics
/// - reward `100` on reaching `position ≥ 0.45` (terminates), minus `0.1 a²` of the *unclipped*
///   action every step; 999-step time limit
/// - reset: `position ~ U(-0.6, -0.4)`, `velocity = 0`
///
/// gymnasium keeps the state in float32 and NumPy 2 does the arithmetic there (Python floats
/// are weak), so this does too; only `cos` runs in float64, as `math.cos` does.
pub struct MountainCarContinuous {
    spec: RunSpec,
    rng: StdRng,
    state: Option<[f32; 2]>,
}

impl MountainCarContinuous {
    pub const MIN_POSITION: f32 = -1.2;
    pub const MAX_POSITION: f32 = 0.6;
    pub const MAX_SPEED: f32 = 0.07;
    pub const GOAL_POSITION: f32 = 0.45;
    pub const GOAL_VELOCITY: f32 = 0.0;
    pub const POWER: f32 = 0.0015;

    pub fn new() -> Self {
        Self {
            spec: RunSpec {
                env_id: "MountainCarContinuous-v0".into(),
                observation_space: BoxSpace {
                    low: vec![Self::MIN_POSITION, -Self::MAX_SPEED],
                    high: vec![Self::MAX_POSITION, Self::MAX_SPEED],
                },
                action_space: BoxSpace::uniform(1, -1.0, 1.0),
                max_episode_steps: 999,
                aux_target_dims: None,
            },
            rng: rng_from(None),
            state: None,
        }
    }

    pub fn set_state(&mut self, position: f32, velocity: f32) {
        self.state = Some([position, velocity]);
    }

    pub fn state(&self) -> Option<[f32; 2]> {
        self.state
    }
}

impl Default for MountainCarContinuous {
    fn default() -> Self {
        Self::new()
    }
}

impl Env for MountainCarContinuous {
    fn spec(&self) -> &RunSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]) -> Result<(), EnvError> {
        start_reset(&self.spec, &mut self.rng, seed, obs)?;
        let position = self.rng.random_range(-0.6f64..-0.4) as f32;
        self.state = Some([position, 0.0]);
        obs.copy_from_slice(&[position, 0.0]);
        Ok(())
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<Outcome, EnvError> {
        check_step(&self.spec, action, obs)?;
        let [mut position, mut velocity] = self
            .state
            .ok_or_else(|| EnvError::NotReset(self.spec.env_id.clone()))?;
        let force = action[0].clamp(-1.0, 1.0);
        velocity += force * Self::POWER - (0.0025 * (3.0 * f64::from(position)).cos()) as f32;
        velocity = velocity.clamp(-Self::MAX_SPEED, Self::MAX_SPEED);
        position += velocity;
        position = position.clamp(Self::MIN_POSITION, Self::MAX_POSITION);
        if position == Self::MIN_POSITION && velocity < 0.0 {
            velocity = 0.0;
        }
        let terminated = position >= Self::GOAL_POSITION && velocity >= Self::GOAL_VELOCITY;
        let a = f64::from(action[0]);
        let reward = if terminated { 100.0 } else { 0.0 } - a * a * 0.1;
        self.state = Some([position, velocity]);
        obs.copy_from_slice(&[position, velocity]);
        Ok(Outcome {
            reward,
            terminated,
            truncated: false,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pendulum_step_matches_the_published_equations() {
        let mut env = Pendulum::new();
        let mut obs = [0.0f32; 3];
        // θ = 1, θ̇ = 0.5, u = 1.5:
        // θ̈ dt = (3·10/2·sin 1 + 3·1.5)·0.05 = (15·0.8414709848 + 4.5)·0.05 = 0.8561032386
        // θ̇' = 0.5 + 0.8561032386 = 1.3561032386, θ' = 1 + 0.05·θ̇' = 1.0678051619
        // cost = 1 + 0.1·0.25 + 0.001·2.25 = 1.02725
        env.set_state(1.0, 0.5);
        let out = env.step(&[1.5], &mut obs).unwrap();
        let [th, thdot] = env.state().unwrap();
        assert!((thdot - 1.356_103_238_6).abs() < 1e-9, "{thdot}");
        assert!((th - 1.067_805_161_9).abs() < 1e-9, "{th}");
        assert!((out.reward + 1.02725).abs() < 1e-9, "{}", out.reward);
        assert!((f64::from(obs[0]) - th.cos()).abs() < 1e-7);
        assert!((f64::from(obs[1]) - th.sin()).abs() < 1e-7);
        assert!(!out.terminated && !out.truncated);
    }

    #[test]
    fn pendulum_clips_torque_speed_and_normalizes_angle() {
        let mut env = Pendulum::new();
        let mut obs = [0.0f32; 3];
        // Torque 10 is clipped to 2; speed 7.9 + big push is clipped to 8.
        env.set_state(PI / 2.0, 7.9);
        let out = env.step(&[10.0], &mut obs).unwrap();
        let [_, thdot] = env.state().unwrap();
        assert_eq!(thdot, 8.0);
        // cost uses the clipped torque: (π/2)² + 0.1·7.9² + 0.001·4
        let want = (PI / 2.0).powi(2) + 0.1 * 7.9 * 7.9 + 0.004;
        assert!((out.reward + want).abs() < 1e-6);
        assert!((angle_normalize(2.5) - 2.5).abs() < 1e-12);
        assert!((angle_normalize(4.0) - (4.0 - 2.0 * PI)).abs() < 1e-12);
        assert!((angle_normalize(-0.5 - 2.0 * PI) + 0.5).abs() < 1e-12);
    }

    #[test]
    fn pendulum_reset_is_seeded_and_in_range() {
        let mut a = Pendulum::new();
        let mut b = Pendulum::new();
        let (mut oa, mut ob) = ([0.0f32; 3], [0.0f32; 3]);
        for seed in 0..200 {
            a.reset(Some(seed), &mut oa).unwrap();
            b.reset(Some(seed), &mut ob).unwrap();
            assert_eq!(oa, ob);
            let [th, thdot] = a.state().unwrap();
            assert!((-PI..PI).contains(&th) && (-1.0..1.0).contains(&thdot));
        }
    }

    #[test]
    fn mountain_car_matches_the_published_equations() {
        let mut env = MountainCarContinuous::new();
        let mut obs = [0.0f32; 2];
        env.set_state(-0.5, 0.01);
        let out = env.step(&[0.8], &mut obs).unwrap();
        // v' = 0.01 + 0.8·0.0015 − 0.0025·cos(−1.5) = 0.0112 − 0.000176842 = 0.011023158
        let v = 0.01 + 0.8 * 0.0015 - 0.0025 * (-1.5f64).cos();
        assert!((f64::from(obs[1]) - v).abs() < 1e-7, "{}", obs[1]);
        assert!((f64::from(obs[0]) - (-0.5 + v)).abs() < 1e-7);
        assert!((out.reward + 0.064).abs() < 1e-6);
        // An action of 3 is clipped to 1 in the dynamics but charged 0.1·9 in the reward.
        env.set_state(-0.5, 0.0);
        let out = env.step(&[3.0], &mut obs).unwrap();
        assert!((out.reward + 0.9).abs() < 1e-6);
        let v = 0.0015 - 0.0025 * (-1.5f64).cos();
        assert!((f64::from(obs[1]) - v).abs() < 1e-7);
    }

    #[test]
    fn mountain_car_walls_and_goal() {
        let mut env = MountainCarContinuous::new();
        let mut obs = [0.0f32; 2];
        // Hitting the left wall stops the car.
        env.set_state(-1.19, -0.05);
        env.step(&[-1.0], &mut obs).unwrap();
        assert_eq!(obs, [MountainCarContinuous::MIN_POSITION, 0.0]);
        // Crossing 0.45 with positive velocity terminates with the bonus.
        env.set_state(0.44, 0.05);
        let out = env.step(&[0.0], &mut obs).unwrap();
        assert!(out.terminated);
        assert!((out.reward - 100.0).abs() < 1e-9);
        let [p, v] = env.state().unwrap();
        assert!(p >= 0.45 && v > 0.0);
    }

    #[test]
    fn bad_actions_are_errors_not_panics() {
        let mut env = Pendulum::new();
        let mut obs = [0.0f32; 3];
        assert_eq!(
            env.step(&[0.0], &mut obs),
            Err(EnvError::NotReset("Pendulum-v1".into()))
        );
        env.reset(Some(0), &mut obs).unwrap();
        let before = env.state();
        assert!(matches!(
            env.step(&[0.0, 1.0], &mut obs),
            Err(EnvError::BadAction { .. })
        ));
        assert!(matches!(
            env.step(&[f32::NAN], &mut obs),
            Err(EnvError::BadAction { .. })
        ));
        assert!(matches!(
            env.step(&[0.0], &mut [0.0; 2]),
            Err(EnvError::BadObsBuffer { .. })
        ));
        assert_eq!(
            env.state(),
            before,
            "a rejected action must not move the state"
        );
        let mut car = MountainCarContinuous::new();
        car.reset(Some(1), &mut [0.0; 2]).unwrap();
        assert!(car.step(&[f32::INFINITY], &mut [0.0; 2]).is_err());
    }
}
