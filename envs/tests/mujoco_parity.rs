//! Parity with gymnasium itself: gymnasium's own `*-v5` env (Python, the same libmujoco and
//! XML files) records a trajectory with terminations and resets (`mujoco/gymnasium_trajectory.py`);
//! our env starts each episode from the recorded state, replays the recorded float32 actions
//! and must match every observation, reward, reward term and terminated/truncated flag within
//! 1e-6 relative. The reset noise, which those trajectories skip (they start from recorded
//! states), is compared as a distribution: the initial observations of many seeded resets of
//! gymnasium's env and of ours, dimension by dimension (a two-sample Kolmogorov–Smirnov
//! test). Needs `scripts/setup-mujoco --venv` (scripts/test runs it).
#![cfg(feature = "mujoco")]

use apex_envs::mujoco::{
    Ant, HalfCheetah, Hopper, Humanoid, MujocoEnv, Task, Walker2d, mujoco_home,
};
use apex_envs::{Env, TimeLimit};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Command;

/// Steps per trajectory: past HalfCheetah's 1000-step truncation, and several to dozens of
/// terminations in the others.
const STEPS: usize = 1100;
const RTOL: f64 = 1e-6;
/// Below float32's normal range the observation's one rounding is not relative.
const ATOL: f64 = 1e-30;

/// Runs `envs/mujoco/<script>` with `args` in gymnasium's Python, in `dir`.
fn gymnasium(script: &str, args: &[&str], dir: &Path) {
    let python = mujoco_home().join("venv/bin/python");
    assert!(
        python.is_file(),
        "{} is missing: run `scripts/setup-mujoco --venv`",
        python.display()
    );
    // The runtime value: a test binary reused from another checkout (one shared target dir)
    // would carry that checkout's compile-time path.
    let crate_dir = std::env::var_os("CARGO_MANIFEST_DIR")
        .map_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")), PathBuf::from);
    let script = crate_dir.join("mujoco").join(script);
    // MuJoCo's Python side writes MUJOCO_LOG.TXT into its working directory.
    let status = Command::new(&python)
        .current_dir(dir)
        .arg(&script)
        .args(args)
        .status()
        .expect("run gymnasium");
    assert!(status.success(), "{} {args:?} failed", script.display());
}

fn gymnasium_trajectory(id: &str, dir: &Path) -> Value {
    let out = dir.join(format!("{id}.json"));
    let out_arg = out.to_string_lossy().into_owned();
    gymnasium(
        "gymnasium_trajectory.py",
        &[id, &STEPS.to_string(), "0", &out_arg],
        dir,
    );
    serde_json::from_slice(&std::fs::read(&out).expect("read the trajectory")).expect("json")
}

fn hex_bytes(v: &Value) -> Vec<u8> {
    let s = v.as_str().expect("hex string");
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&s[i..i + 2], 16).expect("hex"))
        .collect()
}

fn f64s(v: &Value) -> Vec<f64> {
    hex_bytes(v)
        .chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
        .collect()
}

fn f32s(v: &Value) -> Vec<f32> {
    hex_bytes(v)
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect()
}

/// Asserts each value and keeps the largest relative difference, for the report.
#[derive(Default)]
struct Worst(f64);

impl Worst {
    fn check(&mut self, what: impl Fn() -> String, ours: f64, theirs: f64) {
        let err = (ours - theirs).abs();
        assert!(
            err <= RTOL * theirs.abs().max(ours.abs()) + ATOL,
            "{}: ours {ours}, gymnasium {theirs}",
            what()
        );
        if theirs != 0.0 {
            self.0 = self.0.max(err / theirs.abs());
        }
    }
}

fn parity<T: Task>() {
    let dir = tempfile::tempdir().unwrap();
    let traj = gymnasium_trajectory(T::ID, dir.path());
    let mut env = TimeLimit::new(MujocoEnv::<T>::new().unwrap());
    let mut obs = vec![0.0f32; env.spec().obs_dim()];
    let (mut worst_obs, mut worst) = (Worst::default(), Worst::default());
    let (mut steps, mut terminations, mut truncations) = (0, 0, 0);
    for (e, episode) in traj["episodes"].as_array().unwrap().iter().enumerate() {
        let (qpos, qvel) = (f64s(&episode["qpos"]), f64s(&episode["qvel"]));
        env.reset_with(|inner| inner.reset_to(&qpos, &qvel, &mut obs))
            .unwrap();
        let obs0 = episode["obs"].as_array().unwrap();
        assert_eq!(obs0.len(), obs.len(), "{} observation size", T::ID);
        for (i, (o, g)) in obs.iter().zip(obs0).enumerate() {
            let what = || format!("{} episode {e} reset obs[{i}]", T::ID);
            worst_obs.check(what, f64::from(*o), g.as_f64().unwrap());
        }
        for (t, step) in episode["steps"].as_array().unwrap().iter().enumerate() {
            let at = || format!("{} episode {e} step {t}", T::ID);
            let out = env.step(&f32s(&step["action"]), &mut obs).unwrap();
            for (i, (o, g)) in obs.iter().zip(step["obs"].as_array().unwrap()).enumerate() {
                let what = || format!("{} obs[{i}]", at());
                worst_obs.check(what, f64::from(*o), g.as_f64().unwrap());
            }
            let reward = step["reward"].as_f64().unwrap();
            worst.check(|| format!("{} reward", at()), out.reward, reward);
            let terms = step["terms"].as_object().unwrap();
            assert_eq!(
                env.reward_terms().len(),
                terms.len(),
                "{}: reward terms",
                at()
            );
            for term in env.reward_terms() {
                let theirs = terms[term.name].as_f64().unwrap();
                worst.check(|| format!("{} {}", at(), term.name), term.value, theirs);
            }
            let terminated = step["terminated"].as_bool().unwrap();
            assert_eq!(out.terminated, terminated, "{} terminated", at());
            assert_eq!(
                out.truncated,
                step["truncated"].as_bool().unwrap(),
                "{} truncated",
                at()
            );
            terminations += usize::from(out.terminated);
            truncations += usize::from(out.truncated);
            steps += 1;
        }
    }
    assert_eq!(steps, STEPS);
    println!(
        "{}: {steps} steps, {terminations} terminations, {truncations} truncations, \
         largest relative difference: observations {:.1e} (float32), rewards and terms {:.1e}",
        T::ID,
        worst_obs.0,
        worst.0
    );
}

#[test]
fn half_cheetah_matches_gymnasium() {
    parity::<HalfCheetah>();
}

#[test]
fn hopper_matches_gymnasium() {
    parity::<Hopper>();
}

#[test]
fn walker2d_matches_gymnasium() {
    parity::<Walker2d>();
}

#[test]
fn ant_matches_gymnasium() {
    parity::<Ant>();
}

#[test]
fn humanoid_matches_gymnasium() {
    parity::<Humanoid>();
}

/// Resets on each side: at α = 0.01 over an observation's dimensions, the test tells a noise
/// 50 % wider (checked below) from gymnasium's.
const RESETS: usize = 4000;

/// The two-sample Kolmogorov–Smirnov statistic: the largest gap between the empirical
/// distribution functions of `a` and `b`.
fn ks(a: &mut [f64], b: &mut [f64]) -> f64 {
    a.sort_by(f64::total_cmp);
    b.sort_by(f64::total_cmp);
    let (mut i, mut j, mut d) = (0, 0, 0.0f64);
    while i < a.len() && j < b.len() {
        let x = a[i].min(b[j]);
        while i < a.len() && a[i] <= x {
            i += 1;
        }
        while j < b.len() && b[j] <= x {
            j += 1;
        }
        d = d.max((i as f64 / a.len() as f64 - j as f64 / b.len() as f64).abs());
    }
    d
}

fn reset_noise<T: Task>() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("resets.json");
    let out_arg = out.to_string_lossy().into_owned();
    gymnasium(
        "gymnasium_resets.py",
        &[T::ID, &RESETS.to_string(), &out_arg],
        dir.path(),
    );
    let theirs: Value = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
    let theirs: Vec<Vec<f64>> = theirs["obs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|o| {
            let row = o.as_array().unwrap().iter();
            // Rounded as ours are: observations are float32 (a constant like a body's mass is
            // otherwise "another distribution" by its last bits).
            row.map(|x| x.as_f64().unwrap() as f32 as f64).collect()
        })
        .collect();
    let mut env = MujocoEnv::<T>::new().unwrap();
    let dim = env.spec().obs_dim();
    let mut obs = vec![0.0f32; dim];
    let ours: Vec<Vec<f64>> = (0..RESETS as u64)
        .map(|seed| {
            // Seeds gymnasium did not use: the same distribution, not the same draws.
            env.reset(Some(1_000_000 + seed), &mut obs).unwrap();
            obs.iter().map(|&x| x as f64).collect()
        })
        .collect();
    assert_eq!(theirs[0].len(), dim);
    // The critical value of the KS statistic for two samples of n at level α / dim.
    let n = RESETS as f64;
    let alpha = 0.01 / dim as f64;
    let critical = (-(alpha / 2.0).ln() / 2.0).sqrt() * (2.0 / n).sqrt();
    // Dimension k of every row, its spread about the mean widened by `scale`.
    let column = |rows: &[Vec<f64>], k: usize, scale: f64| -> Vec<f64> {
        let mean = rows.iter().map(|r| r[k]).sum::<f64>() / rows.len() as f64;
        rows.iter().map(|r| mean + (r[k] - mean) * scale).collect()
    };
    let mut worst = (0.0f64, 0);
    let mut told_apart = 0;
    for k in 0..dim {
        let d = ks(&mut column(&ours, k, 1.0), &mut column(&theirs, k, 1.0));
        if d > worst.0 {
            worst = (d, k);
        }
        // The same test sees a noise 50 % wider (where the dimension varies at all).
        let wider = ks(&mut column(&ours, k, 1.5), &mut column(&theirs, k, 1.0));
        told_apart += (wider > critical) as usize;
    }
    assert!(
        worst.0 <= critical,
        "{}: initial observation {} is distributed otherwise than gymnasium's (KS {:.4} > {:.4}; \
         ours {:?}…, gymnasium's {:?}…)",
        T::ID,
        worst.1,
        worst.0,
        critical,
        &column(&ours, worst.1, 1.0)[..3],
        &column(&theirs, worst.1, 1.0)[..3],
    );
    assert!(
        told_apart > 0,
        "{}: the test cannot tell a 50 % wider noise apart",
        T::ID
    );
    eprintln!(
        "{}: {RESETS} resets, worst KS {:.4} (dimension {}) <= {:.4}; a 50 % wider noise is told apart in {told_apart} of {dim} dimensions",
        T::ID,
        worst.0,
        worst.1,
        critical
    );
}

#[test]
fn reset_noise_is_distributed_as_gymnasiums() {
    reset_noise::<HalfCheetah>();
    reset_noise::<Hopper>();
    reset_noise::<Walker2d>();
    reset_noise::<Ant>();
    reset_noise::<Humanoid>();
}
