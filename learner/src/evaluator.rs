//! Evaluation episodes on their own thread, so updates go on meanwhile. The policy is a
//! snapshot taken when the evaluation is submitted; results come back in order.

use crate::config::LearnerConfig;
use apex_envs::{EvalResult, evaluate, make};
use apex_nets::Policy;
use std::sync::mpsc;

/// What an evaluation was taken of.
pub struct Job {
    pub policy: Policy,
    pub env_steps: u64,
    pub grad_steps: u64,
    pub srank: usize,
}

/// A finished evaluation.
pub struct Evaluated {
    pub env_steps: u64,
    pub grad_steps: u64,
    pub srank: usize,
    pub result: Result<EvalResult, String>,
}

pub struct Evaluator {
    jobs: Option<mpsc::Sender<Job>>,
    results: mpsc::Receiver<Evaluated>,
    thread: Option<std::thread::JoinHandle<()>>,
    in_flight: usize,
}

impl Evaluator {
    pub fn new(cfg: &LearnerConfig) -> Self {
        let (jobs, rx) = mpsc::channel::<Job>();
        let (tx, results) = mpsc::channel();
        let (id, episodes, seed) = (cfg.env_id.clone(), cfg.eval_episodes, cfg.eval_seed());
        let thread = std::thread::Builder::new()
            .name("evaluator".into())
            .spawn(move || {
                for job in rx {
                    let act = |obs: &[f32]| job.policy.act(obs, None);
                    let result =
                        evaluate(act, || make(&id), episodes, seed).map_err(|e| e.to_string());
                    let done = Evaluated {
                        env_steps: job.env_steps,
                        grad_steps: job.grad_steps,
                        srank: job.srank,
                        result,
                    };
                    if tx.send(done).is_err() {
                        break;
                    }
                }
            })
            .ok();
        Self {
            jobs: Some(jobs),
            results,
            thread,
            in_flight: 0,
        }
    }

    /// Queues an evaluation; skipped while two are pending (a backlog would only slow the
    /// updates, and a newer one follows).
    pub fn submit(&mut self, job: Job) {
        if self.in_flight < 2
            && let Some(jobs) = &self.jobs
            && jobs.send(job).is_ok()
        {
            self.in_flight += 1;
        }
    }

    /// The evaluations finished so far; with `block`, every pending one.
    pub fn poll(&mut self, block: bool) -> Vec<Evaluated> {
        let mut out = Vec::new();
        if block {
            while self.in_flight > out.len() {
                match self.results.recv() {
                    Ok(r) => out.push(r),
                    Err(_) => break,
                }
            }
        }
        out.extend(self.results.try_iter());
        self.in_flight -= out.len().min(self.in_flight);
        out
    }
}

impl Drop for Evaluator {
    fn drop(&mut self) {
        self.jobs = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
