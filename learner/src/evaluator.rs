//! Evaluation episodes, where [`EvalOn`] says: on the learner's own thread, so updates go on
//! meanwhile (the policy is a snapshot taken when the evaluation is submitted; results come
//! back in order), or on an actor, where the env is (its weights carry the learner's
//! [`EvalOrder`] until the actor's [`EvalReport`] comes back through the replay).

use crate::config::{EvalOn, LearnerConfig};
use crate::learner::{Experience, TrainError};
use apex_envs::{EvalResult, evaluate, make};
use apex_nets::Policy;
use apex_proto::wire::EvalOrder;
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// What an evaluation was taken of.
#[derive(Clone, Copy, Debug)]
pub struct Job {
    pub env_steps: u64,
    pub grad_steps: u64,
    pub srank: usize,
}

/// A finished evaluation.
pub struct Evaluated {
    pub job: Job,
    pub result: Result<EvalResult, String>,
}

pub enum Evaluator {
    Learner(Local),
    Actor(OnActors),
}

impl Evaluator {
    pub fn new(cfg: &LearnerConfig) -> Self {
        match cfg.eval_on {
            EvalOn::Learner => Self::Learner(Local::new(cfg)),
            EvalOn::Actor => Self::Actor(OnActors {
                episodes: cfg.eval_episodes as u32,
                seed: cfg.eval_seed(),
                next_id: 1,
                pending: None,
            }),
        }
    }

    /// The evaluation actors are to run now, which every weights broadcast carries.
    pub fn order(&self) -> Option<EvalOrder> {
        match self {
            Self::Learner(_) => None,
            Self::Actor(a) => a.pending.map(|(order, _)| order),
        }
    }

    /// Queues an evaluation of the policy `policy` makes; skipped while as many are pending as
    /// this kind runs at once (a backlog would only slow the updates, and a newer one follows).
    pub fn submit(&mut self, job: Job, policy: impl FnOnce() -> Policy) {
        match self {
            Self::Learner(l) => l.submit(job, policy()),
            Self::Actor(a) if a.pending.is_none() => {
                let order = EvalOrder {
                    id: a.next_id,
                    episodes: a.episodes,
                    seed: a.seed,
                };
                a.next_id += 1;
                a.pending = Some((order, job));
            }
            Self::Actor(_) => {}
        }
    }

    /// The evaluations finished so far; with `wait`, every pending one, waiting for it at
    /// most that long (an evaluation on an actor may never come: the run is ending).
    pub fn poll(
        &mut self,
        exp: &mut dyn Experience,
        wait: Option<Duration>,
    ) -> Result<Vec<Evaluated>, TrainError> {
        match self {
            Self::Learner(l) => Ok(l.poll(wait.is_some())),
            Self::Actor(a) => a.poll(exp, wait),
        }
    }
}

/// Evaluations on the learner's own thread and envs.
pub struct Local {
    jobs: Option<mpsc::Sender<(Job, Policy)>>,
    results: mpsc::Receiver<Evaluated>,
    thread: Option<std::thread::JoinHandle<()>>,
    in_flight: usize,
}

impl Local {
    fn new(cfg: &LearnerConfig) -> Self {
        let (jobs, rx) = mpsc::channel::<(Job, Policy)>();
        let (tx, results) = mpsc::channel();
        let (id, episodes, seed) = (cfg.env_id.clone(), cfg.eval_episodes, cfg.eval_seed());
        let thread = std::thread::Builder::new()
            .name("evaluator".into())
            .spawn(move || {
                for (job, policy) in rx {
                    let act = |obs: &[f32]| policy.act(obs, None);
                    let result =
                        evaluate(act, || make(&id), episodes, seed).map_err(|e| e.to_string());
                    if tx.send(Evaluated { job, result }).is_err() {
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

    fn submit(&mut self, job: Job, policy: Policy) {
        if self.in_flight < 2
            && let Some(jobs) = &self.jobs
            && jobs.send((job, policy)).is_ok()
        {
            self.in_flight += 1;
        }
    }

    fn poll(&mut self, block: bool) -> Vec<Evaluated> {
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

impl Drop for Local {
    fn drop(&mut self) {
        self.jobs = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Evaluations on an actor: one order at a time.
pub struct OnActors {
    episodes: u32,
    seed: u64,
    next_id: u64,
    pending: Option<(EvalOrder, Job)>,
}

impl OnActors {
    fn poll(
        &mut self,
        exp: &mut dyn Experience,
        wait: Option<Duration>,
    ) -> Result<Vec<Evaluated>, TrainError> {
        let start = Instant::now();
        loop {
            for report in exp.eval_reports()? {
                if let Some((order, job)) = self.pending.filter(|(o, _)| o.id == report.id) {
                    self.pending = None;
                    tracing::debug!(
                        actor = report.actor,
                        id = order.id,
                        version = report.version,
                        "evaluated on an actor"
                    );
                    return Ok(vec![Evaluated {
                        job,
                        result: Ok(EvalResult::of(report.returns)),
                    }]);
                }
            }
            match wait {
                Some(limit) if self.pending.is_some() && start.elapsed() < limit => {
                    std::thread::sleep(Duration::from_millis(20))
                }
                Some(_) if self.pending.is_some() => {
                    tracing::warn!(
                        waited_s = start.elapsed().as_secs(),
                        "no actor reported the last evaluation"
                    );
                    self.pending = None;
                    return Ok(Vec::new());
                }
                _ => return Ok(Vec::new()),
            }
        }
    }
}
