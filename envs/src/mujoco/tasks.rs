//! The five locomotion tasks of the paper's tables, each transcribed from gymnasium 1.4's
//! `*_v5.py` with its default arguments. Observations are float64 in gymnasium and float32
//! here (one rounding); everything else is computed in gymnasium's precision.

use super::{Data, Task, VelNoise, np_sum, np_sum_squares};
use mujoco_rs::prelude::MjModel;

/// `ctrl_cost_weight * np.sum(np.square(action))` of a float32 action: NumPy 2 keeps it in
/// float32 (a Python float is a weak scalar).
fn ctrl_cost_f32(weight: f32, action: &[f32]) -> f64 {
    f64::from(weight * np_sum_squares(action.iter().copied()))
}

fn write_all(obs: &mut [f32], parts: &[&[f64]]) {
    let mut i = 0;
    for part in parts {
        for &v in *part {
            obs[i] = v as f32;
            i += 1;
        }
    }
}

/// The planar walkers' observation: `qpos[1:]` and `clip(qvel, -10, 10)` (Hopper, Walker2d) or
/// the raw `qvel` (HalfCheetah).
fn planar_obs(data: &Data, obs: &mut [f32], clip: Option<f64>) {
    let qpos = &data.qpos()[1..];
    obs[..qpos.len()]
        .iter_mut()
        .zip(qpos)
        .for_each(|(o, &q)| *o = q as f32);
    for (o, &v) in obs[qpos.len()..].iter_mut().zip(data.qvel()) {
        *o = clip.map_or(v, |c| v.clamp(-c, c)) as f32;
    }
}

/// gymnasium's `mass_center`: `Σ m_b · xipos_b / Σ m_b`, x and y.
fn mass_center(data: &Data) -> [f64; 2] {
    let mass = data.model().body_mass();
    let (mut x, mut y) = (0.0, 0.0);
    for (m, p) in mass.iter().zip(data.xipos()) {
        x += m * p[0];
        y += m * p[1];
    }
    let total = np_sum(mass);
    [x / total, y / total]
}

/// HalfCheetah-v5: a planar cheetah runs forward.
///
/// - observation (17): `qpos[1:]` (8: rootz, rooty, 6 joint angles; rootx left out), `qvel` (9)
/// - action (6): joint torques in `[-1, 1]`
/// - reward: `forward = dx/dt` of rootx, `ctrl = -0.1‖a‖²`; never terminates
/// - reset: `qpos ± U(0.1)`, `qvel + 0.1·N(0, 1)`; frame skip 5 (dt 0.05 s); 1000 steps
pub enum HalfCheetah {}

impl Task for HalfCheetah {
    const READS_CFRC_EXT: bool = false;
    const ID: &'static str = "HalfCheetah-v5";
    const XML: &'static str = "half_cheetah.xml";
    const FRAME_SKIP: usize = 5;
    const RESET_NOISE: f64 = 0.1;
    const VEL_NOISE: VelNoise = VelNoise::Normal;
    const TERMS: &'static [&'static str] = &["reward_forward", "reward_ctrl"];

    fn write_obs(data: &Data, obs: &mut [f32]) {
        planar_obs(data, obs, None);
    }
    fn reward(_: &Data, v: [f64; 2], action: &[f32], terms: &mut [f64]) -> f64 {
        let forward = 1.0 * v[0];
        let ctrl = ctrl_cost_f32(0.1, action);
        terms.copy_from_slice(&[forward, -ctrl]);
        forward - ctrl
    }
    fn healthy(_: &Data) -> bool {
        true
    }
}

/// The planar hoppers' reward: `forward = dx/dt`, `survive = 1` while healthy, `ctrl = -0.001‖a‖²`.
fn hopper_reward(healthy: bool, v: [f64; 2], action: &[f32], terms: &mut [f64]) -> f64 {
    let forward = 1.0 * v[0];
    let survive = if healthy { 1.0 } else { 0.0 };
    let ctrl = ctrl_cost_f32(0.001, action);
    terms.copy_from_slice(&[forward, -ctrl, survive]);
    (forward + survive) - ctrl
}

/// Hopper-v5: a one-legged planar hopper hops forward.
///
/// - observation (11): `qpos[1:]` (5: rootz, rooty, thigh, leg, foot), `clip(qvel, ±10)` (6)
/// - action (3): joint torques in `[-1, 1]`
/// - reward: `forward = dx/dt`, `survive = 1`, `ctrl = -0.001‖a‖²`
/// - terminates unless every `qpos[2:], qvel` is in (-100, 100), z > 0.7 and |angle| < 0.2
/// - reset: `qpos, qvel ± U(0.005)`; frame skip 4 (dt 0.008 s); 1000 steps
pub enum Hopper {}

impl Task for Hopper {
    const READS_CFRC_EXT: bool = false;
    const ID: &'static str = "Hopper-v5";
    const XML: &'static str = "hopper.xml";
    const FRAME_SKIP: usize = 4;
    const RESET_NOISE: f64 = 0.005;
    const VEL_NOISE: VelNoise = VelNoise::Uniform;
    const TERMS: &'static [&'static str] = &["reward_forward", "reward_ctrl", "reward_survive"];

    fn write_obs(data: &Data, obs: &mut [f32]) {
        planar_obs(data, obs, Some(10.0));
    }
    fn reward(data: &Data, v: [f64; 2], action: &[f32], terms: &mut [f64]) -> f64 {
        hopper_reward(Self::healthy(data), v, action, terms)
    }
    fn healthy(data: &Data) -> bool {
        let (qpos, qvel) = (data.qpos(), data.qvel());
        let (z, angle) = (qpos[1], qpos[2]);
        let state_ok = qpos[2..]
            .iter()
            .chain(qvel)
            .all(|&s| -100.0 < s && s < 100.0);
        state_ok && 0.7 < z && z < f64::INFINITY && -0.2 < angle && angle < 0.2
    }
}

/// Walker2d-v5: a planar biped walks forward (`walker2d_v5.xml`: both feet with the same
/// friction).
///
/// - observation (17): `qpos[1:]` (8), `clip(qvel, ±10)` (9)
/// - action (6): joint torques in `[-1, 1]`
/// - reward: `forward = dx/dt`, `survive = 1`, `ctrl = -0.001‖a‖²`
/// - terminates unless 0.8 < z < 2 and |angle| < 1
/// - reset: `qpos, qvel ± U(0.005)`; frame skip 4 (dt 0.008 s); 1000 steps
pub enum Walker2d {}

impl Task for Walker2d {
    const READS_CFRC_EXT: bool = false;
    const ID: &'static str = "Walker2d-v5";
    const XML: &'static str = "walker2d_v5.xml";
    const FRAME_SKIP: usize = 4;
    const RESET_NOISE: f64 = 0.005;
    const VEL_NOISE: VelNoise = VelNoise::Uniform;
    const TERMS: &'static [&'static str] = &["reward_forward", "reward_ctrl", "reward_survive"];

    fn write_obs(data: &Data, obs: &mut [f32]) {
        planar_obs(data, obs, Some(10.0));
    }
    fn reward(data: &Data, v: [f64; 2], action: &[f32], terms: &mut [f64]) -> f64 {
        hopper_reward(Self::healthy(data), v, action, terms)
    }
    fn healthy(data: &Data) -> bool {
        let (z, angle) = (data.qpos()[1], data.qpos()[2]);
        0.8 < z && z < 2.0 && -1.0 < angle && angle < 1.0
    }
}

/// Ant-v5: a four-legged ant walks forward in 3-D.
///
/// - observation (105): `qpos[2:]` (13; x, y left out), `qvel` (14), and the external contact
///   forces `clip(cfrc_ext[1:], -1, 1)` (13 bodies × 6)
/// - action (8): hip and ankle torques in `[-1, 1]`
/// - reward: `forward = dx/dt` of the torso, `survive = 1`, `ctrl = -0.5‖a‖²`,
///   `contact = -5e-4‖clip(cfrc_ext, -1, 1)‖²`
/// - terminates when the state is not finite or the torso's z leaves [0.2, 1.0]
/// - reset: `qpos ± U(0.1)`, `qvel + 0.1·N(0, 1)`; frame skip 5 (dt 0.05 s); 1000 steps
/// - OFENet's default aux target: the 27 qpos/qvel dims (contact forces left out, as in the paper)
pub enum Ant {}

fn clipped_contact_forces(data: &Data) -> impl ExactSizeIterator<Item = f64> + '_ {
    (data.cfrc_ext().as_flattened().iter()).map(|&f| f.clamp(-1.0, 1.0))
}

impl Task for Ant {
    const READS_CFRC_EXT: bool = true;
    const ID: &'static str = "Ant-v5";
    const XML: &'static str = "ant.xml";
    const FRAME_SKIP: usize = 5;
    const RESET_NOISE: f64 = 0.1;
    const VEL_NOISE: VelNoise = VelNoise::Normal;
    const TERMS: &'static [&'static str] = &[
        "reward_forward",
        "reward_ctrl",
        "reward_contact",
        "reward_survive",
    ];

    fn obs_dim(m: &MjModel) -> usize {
        (m.ffi().nq - 2 + m.ffi().nv + 6 * (m.ffi().nbody - 1)) as usize
    }
    fn position(data: &Data) -> [f64; 2] {
        let torso = data.xpos()[1];
        [torso[0], torso[1]]
    }
    fn write_obs(data: &Data, obs: &mut [f32]) {
        let (qpos, qvel) = (&data.qpos()[2..], data.qvel());
        write_all(obs, &[qpos, qvel]);
        let forces = clipped_contact_forces(data).skip(6);
        for (o, f) in obs[qpos.len() + qvel.len()..].iter_mut().zip(forces) {
            *o = f as f32;
        }
    }
    fn reward(data: &Data, v: [f64; 2], action: &[f32], terms: &mut [f64]) -> f64 {
        let forward = v[0] * 1.0;
        let survive = if Self::healthy(data) { 1.0 } else { 0.0 };
        let ctrl = ctrl_cost_f32(0.5, action);
        let contact = 5e-4 * np_sum_squares(clipped_contact_forces(data));
        terms.copy_from_slice(&[forward, -ctrl, -contact, survive]);
        (forward + survive) - (ctrl + contact)
    }
    fn healthy(data: &Data) -> bool {
        let finite = data.qpos().iter().chain(data.qvel()).all(|s| s.is_finite());
        let z = data.qpos()[2];
        finite && (0.2..=1.0).contains(&z)
    }
    fn aux_target_dims(m: &MjModel) -> Option<Vec<usize>> {
        Some((0..(m.ffi().nq - 2 + m.ffi().nv) as usize).collect())
    }
}

/// Humanoid-v5: a 3-D humanoid runs forward without falling.
///
/// - observation (348): `qpos[2:]` (22), `qvel` (23), `cinert[1:]` (13 × 10), `cvel[1:]`
///   (13 × 6), `qfrc_actuator[6:]` (17), the external contact forces `cfrc_ext[1:]` (13 × 6)
/// - action (17): joint torques in `[-0.4, 0.4]`
/// - reward: `forward = 1.25 · dx/dt` of the centre of mass, `survive = 5`,
///   `ctrl = -0.1‖ctrl‖²`, `contact = -min(5e-7‖cfrc_ext‖², 10)`
/// - terminates when the torso's z leaves (1, 2)
/// - reset: `qpos, qvel ± U(0.01)`; frame skip 5 (dt 0.015 s); 1000 steps
/// - OFENet's default aux target: every dim but the 78 contact forces (as in the paper)
pub enum Humanoid {}

impl Task for Humanoid {
    const READS_CFRC_EXT: bool = true;
    const ID: &'static str = "Humanoid-v5";
    const XML: &'static str = "humanoid.xml";
    const FRAME_SKIP: usize = 5;
    const RESET_NOISE: f64 = 0.01;
    const VEL_NOISE: VelNoise = VelNoise::Uniform;
    const TERMS: &'static [&'static str] = &[
        "reward_survive",
        "reward_forward",
        "reward_ctrl",
        "reward_contact",
    ];

    fn obs_dim(m: &MjModel) -> usize {
        let (nq, nv, nb) = (m.ffi().nq, m.ffi().nv, m.ffi().nbody - 1);
        (nq - 2 + nv + 10 * nb + 6 * nb + (nv - 6) + 6 * nb) as usize
    }
    fn position(data: &Data) -> [f64; 2] {
        mass_center(data)
    }
    fn write_obs(data: &Data, obs: &mut [f32]) {
        write_all(
            obs,
            &[
                &data.qpos()[2..],
                data.qvel(),
                data.cinert()[1..].as_flattened(),
                data.cvel()[1..].as_flattened(),
                &data.qfrc_actuator()[6..],
                data.cfrc_ext()[1..].as_flattened(),
            ],
        );
    }
    fn reward(data: &Data, v: [f64; 2], _: &[f32], terms: &mut [f64]) -> f64 {
        let forward = 1.25 * v[0];
        let survive = if Self::healthy(data) { 5.0 } else { 0.0 };
        // Humanoid's control cost reads `data.ctrl` (float64), not the float32 action.
        let ctrl = 0.1 * np_sum_squares(data.ctrl().iter().copied());
        let contact = (5e-7 * np_sum_squares(data.cfrc_ext().as_flattened().iter().copied()))
            .clamp(f64::NEG_INFINITY, 10.0);
        terms.copy_from_slice(&[survive, forward, -ctrl, -contact]);
        (forward + survive) - (ctrl + contact)
    }
    fn healthy(data: &Data) -> bool {
        let z = data.qpos()[2];
        1.0 < z && z < 2.0
    }
    fn aux_target_dims(m: &MjModel) -> Option<Vec<usize>> {
        let contact = 6 * (m.ffi().nbody - 1) as usize;
        Some((0..Self::obs_dim(m) - contact).collect())
    }
}
