//! gymnasium 1.4's MuJoCo locomotion tasks (`*-v5`) on real MuJoCo: mujoco-rs 7.0.0 linked to
//! `libmujoco.so.3.17.0` from the PyPI wheel, loading gymnasium's own model XML files, so the
//! physics is the same code on the same model as `gymnasium.make("HalfCheetah-v5")`.
//! `scripts/setup-mujoco` installs both into `$APEX_MUJOCO_HOME` (default `/var/tmp/apex-mujoco`).
//!
//! [`MujocoEnv`] is gymnasium's `MujocoEnv` (reset, `set_state`, `do_simulation` with frame skip
//! and `mj_rnePostConstraint`); each task in [`tasks`] is one `*_v5.py`: observation, reward
//! terms, health. Where gymnasium's arithmetic runs in NumPy float32 (the control cost of a
//! float32 action) or sums with NumPy's pairwise order, so does this, see [`np_sum`].

mod tasks;

pub use tasks::{Ant, HalfCheetah, Hopper, Humanoid, Walker2d};

use crate::env::{check_obs, check_step, rng_from, start_reset};
use crate::{Env, EnvError, Outcome, RewardTerm};
use apex_proto::{BoxSpace, RunSpec};
use mujoco_rs::prelude::{MjData, MjLogMessage, MjModel, MjtLogLevel, set_log_handler};
use rand::Rng;
use rand::rngs::StdRng;
use rand_distr::StandardNormal;
use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::{Arc, Mutex, OnceLock};

/// Where the library and gymnasium's model files are: `$APEX_MUJOCO_HOME`, else the bundle
/// this binary runs from (`scripts/bundle DIR`: `DIR/bin/apex`, `DIR/lib`, `DIR/assets`), else
/// where `scripts/setup-mujoco` puts them.
pub fn mujoco_home() -> PathBuf {
    if let Some(home) = std::env::var_os("APEX_MUJOCO_HOME") {
        return PathBuf::from(home);
    }
    let bundle = std::env::current_exe()
        .ok()
        .and_then(|exe| Some(exe.parent()?.parent()?.to_path_buf()))
        .filter(|dir| dir.join("assets").is_dir() && dir.join("lib").is_dir());
    bundle.unwrap_or_else(|| PathBuf::from("/var/tmp/apex-mujoco"))
}

/// How a task perturbs the initial velocities (`reset_model`).
#[derive(Clone, Copy, Debug)]
pub enum VelNoise {
    /// `init_qvel + scale · N(0, 1)`
    Normal,
    /// `init_qvel + U(-scale, scale)`
    Uniform,
}

/// One gymnasium `*_v5.py`: what differs between the locomotion tasks.
pub trait Task: Send + 'static {
    const ID: &'static str;
    const XML: &'static str;
    const FRAME_SKIP: usize;
    const RESET_NOISE: f64;
    const VEL_NOISE: VelNoise;
    /// Whether observation or reward read `cfrc_ext`, which only `mj_rnePostConstraint` computes
    /// (gymnasium calls it after every step; it changes no state, so tasks that never read its
    /// output skip it).
    const READS_CFRC_EXT: bool;
    /// The reward terms of `info`, in the order [`Task::reward`] fills them.
    const TERMS: &'static [&'static str];

    /// Observation size; the default is the planar tasks' `qpos[1:]` and `qvel`.
    fn obs_dim(model: &MjModel) -> usize {
        (model.ffi().nq + model.ffi().nv - 1) as usize
    }
    /// The position whose finite difference is the forward velocity (x, and y where it has
    /// one); the default is the planar tasks' rootx, `qpos[0]`.
    fn position(data: &Data) -> [f64; 2] {
        [data.qpos()[0], 0.0]
    }
    fn write_obs(data: &Data, obs: &mut [f32]);
    /// The reward, with its terms written into `terms` (gymnasium's `reward_*` entries of `info`).
    fn reward(data: &Data, velocity: [f64; 2], action: &[f32], terms: &mut [f64]) -> f64;
    /// `terminated` is `!healthy`; tasks that never terminate return true.
    fn healthy(data: &Data) -> bool;
    /// The observation dims OFENet's auxiliary task predicts by default: the paper leaves out
    /// the external contact forces; `None` = all.
    fn aux_target_dims(_model: &MjModel) -> Option<Vec<usize>> {
        None
    }
}

pub type Data = MjData<Arc<MjModel>>;

/// MuJoCo's warnings (an unstable simulation, a deprecated XML attribute) go to the process's
/// log instead of straight to the console.
fn log_to_tracing(message: &MjLogMessage) {
    let body = message.body().unwrap_or_default();
    // Its info topics are compile timings and the like: debug detail, not news.
    match message.level() {
        MjtLogLevel::mjLOG_DEBUG | MjtLogLevel::mjLOG_INFO => {
            tracing::debug!("MuJoCo: {} {body}", message.subject())
        }
        _ => tracing::warn!("MuJoCo: {} {body}", message.subject()),
    }
}

/// Models load once per process (the Humanoid XML also warns once, not once per env).
fn load_model(id: &str, xml: &'static str) -> Result<Arc<MjModel>, EnvError> {
    static MODELS: OnceLock<Mutex<HashMap<&'static str, Arc<MjModel>>>> = OnceLock::new();
    let mut models = MODELS
        .get_or_init(|| {
            // SAFETY: the first model load of the process: no MuJoCo object exists yet, so no
            // other thread uses MuJoCo; OnceLock runs this once.
            unsafe { set_log_handler(log_to_tracing) };
            Default::default()
        })
        .lock()
        .unwrap_or_else(|p| p.into_inner());
    if let Some(m) = models.get(xml) {
        return Ok(m.clone());
    }
    let path = mujoco_home().join("assets").join(xml);
    if !path.is_file() {
        return Err(EnvError::Unavailable {
            id: id.to_string(),
            reason: format!(
                "the model file {} is missing; `scripts/setup-mujoco` installs it",
                path.display()
            ),
        });
    }
    let model = MjModel::from_xml(&path).map_err(|e| EnvError::Unavailable {
        id: id.to_string(),
        reason: format!("MuJoCo cannot load {}: {e}", path.display()),
    })?;
    let model = Arc::new(model);
    models.insert(xml, model.clone());
    Ok(model)
}

/// gymnasium's `MujocoEnv` specialised to one task.
pub struct MujocoEnv<T: Task> {
    spec: RunSpec,
    data: Data,
    rng: StdRng,
    init_qpos: Vec<f64>,
    init_qvel: Vec<f64>,
    /// `model.opt.timestep * frame_skip`, gymnasium's `dt`.
    dt: f64,
    terms: Vec<RewardTerm>,
    values: Vec<f64>,
    ready: bool,
    _task: std::marker::PhantomData<T>,
}

impl<T: Task> MujocoEnv<T> {
    pub fn new() -> Result<Self, EnvError> {
        let model = load_model(T::ID, T::XML)?;
        let data = MjData::new(model.clone());
        let (low, high): (Vec<f32>, Vec<f32>) = model
            .actuator_ctrlrange()
            .iter()
            .map(|[lo, hi]| (*lo as f32, *hi as f32))
            .unzip();
        let obs_dim = T::obs_dim(&model);
        Ok(Self {
            spec: RunSpec {
                env_id: T::ID.into(),
                observation_space: BoxSpace {
                    low: vec![f32::NEG_INFINITY; obs_dim],
                    high: vec![f32::INFINITY; obs_dim],
                },
                action_space: BoxSpace { low, high },
                max_episode_steps: 1000,
                aux_target_dims: None,
            },
            init_qpos: data.qpos().to_vec(),
            init_qvel: data.qvel().to_vec(),
            dt: model.opt().timestep * T::FRAME_SKIP as f64,
            terms: T::TERMS
                .iter()
                .map(|&name| RewardTerm { name, value: 0.0 })
                .collect(),
            values: vec![0.0; T::TERMS.len()],
            data,
            rng: rng_from(None),
            ready: false,
            _task: std::marker::PhantomData,
        })
    }

    /// gymnasium's `reset` followed by `set_state(qpos, qvel)`: starts an episode from a given
    /// state (the parity test replays gymnasium's trajectories from their initial states).
    pub fn reset_to(
        &mut self,
        qpos: &[f64],
        qvel: &[f64],
        obs: &mut [f32],
    ) -> Result<(), EnvError> {
        check_obs(&self.spec, obs)?;
        let (nq, nv) = (self.init_qpos.len(), self.init_qvel.len());
        if qpos.len() != nq || qvel.len() != nv || qpos.iter().chain(qvel).any(|v| !v.is_finite()) {
            return Err(EnvError::BadState {
                env: self.spec.env_id.clone(),
                reason: format!(
                    "needs {nq} finite qpos and {nv} finite qvel, got {} and {}",
                    qpos.len(),
                    qvel.len()
                ),
            });
        }
        // mj_resetData also clears the solver's warm start: a reset episode owes nothing to
        // the previous one, bit for bit.
        self.data.reset();
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        self.data.forward();
        T::write_obs(&self.data, obs);
        self.ready = true;
        Ok(())
    }

    /// `(qpos, qvel)`, what the parity test and a user's logging read.
    pub fn state(&self) -> (&[f64], &[f64]) {
        (self.data.qpos(), self.data.qvel())
    }
}

impl<T: Task> Env for MujocoEnv<T> {
    fn spec(&self) -> &RunSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]) -> Result<(), EnvError> {
        start_reset(&self.spec, &mut self.rng, seed, obs)?;
        let s = T::RESET_NOISE;
        let qpos: Vec<f64> = (self.init_qpos.iter())
            .map(|q| q + self.rng.random_range(-s..s))
            .collect();
        let qvel: Vec<f64> = match T::VEL_NOISE {
            VelNoise::Normal => (self.init_qvel.iter())
                .map(|v| v + s * self.rng.sample::<f64, _>(StandardNormal))
                .collect(),
            VelNoise::Uniform => (self.init_qvel.iter())
                .map(|v| v + self.rng.random_range(-s..s))
                .collect(),
        };
        self.reset_to(&qpos, &qvel, obs)
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Result<Outcome, EnvError> {
        check_step(&self.spec, action, obs)?;
        if !self.ready {
            return Err(EnvError::NotReset(self.spec.env_id.clone()));
        }
        let before = T::position(&self.data);
        // MuJoCo clamps ctrl to ctrlrange itself; the control cost sees the raw action, as in
        // gymnasium.
        for (c, &a) in self.data.ctrl_mut().iter_mut().zip(action) {
            *c = f64::from(a);
        }
        for _ in 0..T::FRAME_SKIP {
            self.data.step();
        }
        if T::READS_CFRC_EXT {
            self.data.rne_post_constraint();
        }
        let after = T::position(&self.data);
        let velocity = [
            (after[0] - before[0]) / self.dt,
            (after[1] - before[1]) / self.dt,
        ];
        T::write_obs(&self.data, obs);
        let reward = T::reward(&self.data, velocity, action, &mut self.values);
        for (t, &v) in self.terms.iter_mut().zip(&self.values) {
            t.value = v;
        }
        Ok(Outcome {
            reward,
            terminated: !T::healthy(&self.data),
            truncated: false,
        })
    }

    fn reward_terms(&self) -> &[RewardTerm] {
        &self.terms
    }

    fn aux_target_dims(&self) -> Option<Vec<usize>> {
        T::aux_target_dims(self.data.model())
    }
}

/// `np.sum` of a contiguous 1-D array: NumPy's pairwise summation (blocks of 128, eight
/// accumulators), in the array's own precision. Bit-exact sums keep the rewards equal to
/// gymnasium's, not merely close.
pub(crate) fn np_sum<F>(a: &[F]) -> F
where
    F: Copy + std::ops::Add<Output = F> + Default,
{
    if a.len() <= 128 {
        block_sum(a.iter().copied())
    } else {
        let half = a.len() / 2;
        let half = half - half % 8;
        np_sum(&a[..half]) + np_sum(&a[half..])
    }
}

/// `np.sum(np.square(xs))`: the squares are summed as they come, no buffer (this runs every
/// step).
pub(crate) fn np_sum_squares<F>(xs: impl ExactSizeIterator<Item = F>) -> F
where
    F: Copy + std::ops::Add<Output = F> + std::ops::Mul<Output = F> + Default,
{
    if xs.len() <= 128 {
        block_sum(xs.map(|x| x * x))
    } else {
        np_sum(&xs.map(|x| x * x).collect::<Vec<_>>())
    }
}

/// NumPy's sum of one block of at most 128 values: below 8 in order, else eight accumulators
/// (accumulator `j` takes values `j, j + 8, …`), combined pairwise, then the remainder.
fn block_sum<F>(mut xs: impl ExactSizeIterator<Item = F>) -> F
where
    F: Copy + std::ops::Add<Output = F> + Default,
{
    let n = xs.len();
    // NumPy starts from -0.0, which `x + -0.0 == x` makes the same as starting at the first value.
    let first = xs.next().unwrap_or_default();
    if n < 8 {
        return xs.fold(first, |s, x| s + x);
    }
    let mut r = [first; 8];
    for acc in &mut r[1..] {
        *acc = xs.next().unwrap_or_default();
    }
    let whole = n - n % 8;
    for (i, x) in (8..whole).zip(&mut xs) {
        r[i % 8] = r[i % 8] + x;
    }
    let res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
    xs.fold(res, |s, x| s + x)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ofenet_leaves_out_the_contact_forces_of_ant_and_humanoid() {
        let dims = |env: &dyn Env| {
            env.aux_target_dims()
                .map(|d| (d.len(), env.spec().obs_dim()))
        };
        assert_eq!(dims(&MujocoEnv::<Ant>::new().unwrap()), Some((27, 105)));
        assert_eq!(
            dims(&MujocoEnv::<Humanoid>::new().unwrap()),
            Some((270, 348))
        );
        assert_eq!(dims(&MujocoEnv::<HalfCheetah>::new().unwrap()), None);
    }

    #[test]
    fn bad_states_and_actions_are_errors() {
        let mut env = MujocoEnv::<Hopper>::new().unwrap();
        let mut obs = [0.0f32; 11];
        assert!(matches!(
            env.step(&[0.0; 3], &mut obs),
            Err(EnvError::NotReset(_))
        ));
        let err = env.reset_to(&[0.0; 5], &[0.0; 6], &mut obs).unwrap_err();
        assert!(err.to_string().contains("6 finite qpos"), "{err}");
        assert!(env.reset_to(&[f64::NAN; 6], &[0.0; 6], &mut obs).is_err());
        env.reset(Some(0), &mut obs).unwrap();
        assert!(matches!(
            env.step(&[0.0; 2], &mut obs),
            Err(EnvError::BadAction { .. })
        ));
        assert!(matches!(
            env.step(&[f32::NAN; 3], &mut obs),
            Err(EnvError::BadAction { .. })
        ));
        env.step(&[0.0; 3], &mut obs).unwrap();
    }

    #[test]
    fn np_sum_is_bit_identical_to_numpys() {
        // Expected bits from NumPy 2.4.6: `np.sum(a).view(np.uint32)` of the same float32 array,
        // where every summation order gives a different float32.
        let a: Vec<f32> = (0..300)
            .map(|i| 1.0 + (i as f32) * 1e-4)
            .chain([1e8, -1e8, 3.0])
            .collect();
        assert_eq!(np_sum(&a).to_bits(), 1134209336);
        assert_eq!(np_sum(&a[..5]).to_bits(), 1084229682);
        assert_eq!(np_sum(&a[..20]).to_bits(), 1101014762);
        assert_eq!(np_sum::<f64>(&[]), 0.0);
        // Squares summed as they come equal the sum of the squared array, in and past one block.
        for n in [5, 20, 300] {
            let squares: Vec<f32> = a[..n].iter().map(|x| x * x).collect();
            let direct = np_sum_squares(a[..n].iter().copied());
            assert_eq!(direct.to_bits(), np_sum(&squares).to_bits(), "n = {n}");
        }
    }
}
