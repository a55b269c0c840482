//! The distributed mode's side of the loop: minibatches from the replay server, prefetched so
//! sampling overlaps the update, with new priorities sent back after every update
//! ([`ReplayClient`]), and the policy broadcast to the actor processes ([`Broadcast`]), all
//! over the run's shared-memory services ([`apex_transport`]).

use crate::agent::Agent;
use crate::learner::{Experience, TrainError, WeightSink};
use apex_proto::wire::{
    EvalOrder, EvalReport, Expect, PriorityUpdate, Progress, ReplayStatus, Role, SampleReply,
    SampleRequest, WeightSnapshot,
};
use apex_proto::{Batch, Draw, PrioritizedBatch};
use apex_proto::{RunId, Service};
use apex_replay::ReplayBuffer;
use apex_telemetry::{Counter, Metrics, Seconds};
use apex_transport::{Link, Receiver, Sender, TransportConfig, Wake};
use std::rc::Rc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// How long the learner waits for the replay server to come up.
const CONNECT_TIMEOUT: Duration = Duration::from_secs(60);

/// Opens the learner's services of a run: the client of the replay, the broadcast (to this
/// host's actors and, when the run listens for them, to other hosts'), and the publisher of
/// the learner's [`Progress`] for whoever watches the run (the callback for
/// [`crate::Learner::on_status`]), at most every 100 ms.
pub fn connect(
    run: &RunId,
    transport: &TransportConfig,
    obs_dim: usize,
    act_dim: usize,
    batch_size: usize,
    prefetch: usize,
    metrics: &Metrics,
) -> Result<(ReplayClient, Broadcast, impl FnMut(&Progress) + 'static), TrainError> {
    let link = Rc::new(Link::for_role(
        run,
        transport,
        Role::Learner,
        "apex-learner",
    )?);
    let requests = link.sender(Service::SampleRequest)?;
    let priorities = link.sender(Service::Priorities)?;
    requests.wait_for_receivers(1, CONNECT_TIMEOUT)?;
    priorities.wait_for_receivers(1, CONNECT_TIMEOUT)?;
    let broadcast = Broadcast {
        weights: link.sender(Service::Weights)?,
        run: run.hash(),
        buf: Vec::new(),
        published: metrics.counter(
            "apex_learner_weights_published_total",
            "Weight snapshots broadcast.",
            &[],
        ),
    };
    let client = ReplayClient {
        replies: link.receiver(Service::SampleReply)?,
        status: link.receiver(Service::ReplayStatus)?,
        eval_reports: link.receiver(Service::EvalReports)?,
        wake: link.wake(Role::Learner)?,
        requests,
        priorities,
        expect: Expect {
            run: run.hash(),
            obs_dim,
            act_dim,
        },
        batch_size,
        prefetch,
        outstanding: 0,
        seq: 0,
        updates: 0,
        buf: Vec::new(),
        sample: PrioritizedBatch::default(),
        clock: ReplayClock::default(),
        waited: metrics.seconds(
            "apex_learner_sample_wait_seconds_total",
            "Time spent waiting for minibatches.",
        ),
        _link: link.clone(),
    };
    let progress = link.sender(Service::Progress)?;
    let (hash, mut buf, mut last) = (run.hash(), Vec::new(), None::<Instant>);
    let publish = move |p: &Progress| {
        let _link = &link;
        if last.is_some_and(|t| t.elapsed() < Duration::from_millis(100)) {
            return;
        }
        last = Some(Instant::now());
        p.encode(hash, &mut buf);
        if let Err(e) = progress.refresh().and_then(|_| progress.send(&buf)) {
            tracing::debug!(error = %e, "progress not sent");
        }
    };
    tracing::info!("learner connected to the replay");
    Ok((client, broadcast, publish))
}

pub struct ReplayClient {
    requests: Sender,
    replies: Receiver,
    status: Receiver,
    /// The actors' evaluation reports, through the replay.
    eval_reports: Receiver,
    priorities: Sender,
    wake: Wake,
    expect: Expect,
    batch_size: usize,
    prefetch: usize,
    outstanding: usize,
    /// Sequence numbers of this client's sample requests and priority updates.
    seq: u64,
    updates: u64,
    buf: Vec<u8>,
    /// The newest reply's minibatch, keys and importance weights.
    sample: PrioritizedBatch,
    clock: ReplayClock,
    waited: Seconds,
    _link: Rc<Link>,
}

impl Experience for ReplayClient {
    /// Keeps `sample_prefetch` requests in flight and waits for the next reply. The replay's
    /// rate limiter decides when it answers; each request says what it is `draw`n for (the
    /// replay counts only updates against its replay ratio). A replay that restarted lost
    /// the requests it held: they are asked again when its status shows the new incarnation.
    fn next_batch(&mut self, draw: Draw, stop: &AtomicBool) -> Result<bool, TrainError> {
        self.follow_status(draw)?;
        while self.outstanding < self.prefetch {
            self.encode_request(self.seq, draw);
            self.requests.send(&self.buf)?;
            self.seq += 1;
            self.outstanding += 1;
        }
        let start = Instant::now();
        loop {
            let mut got = None;
            self.replies
                .take_one(|b| got = Some(SampleReply::decode(b, &self.expect)))?;
            match got {
                Some(Ok(reply)) => {
                    self.outstanding = self.outstanding.saturating_sub(1);
                    self.take(reply);
                    self.waited.add(start.elapsed());
                    return Ok(true);
                }
                Some(Err(e)) => {
                    // The replay is ours; a bad reply is a bug worth a loud line, not a crash.
                    self.outstanding = self.outstanding.saturating_sub(1);
                    tracing::error!(error = %e, "bad sample reply dropped");
                }
                None => {
                    if stop.load(Ordering::Relaxed) {
                        return Ok(false);
                    }
                    self.follow_status(draw)?;
                    self.wake.wait(Duration::from_millis(20))?;
                }
            }
        }
    }

    fn batch(&self) -> &Batch {
        &self.sample.batch
    }

    fn weights(&self) -> Option<&[f32]> {
        Some(&self.sample.weights)
    }

    fn priorities(&mut self, grad_step: u64, td_abs: Vec<f32>) -> Result<(), TrainError> {
        PriorityUpdate {
            seq: self.updates,
            grad_step,
            keys: std::mem::take(&mut self.sample.keys),
            priorities: td_abs,
        }
        .encode(self.expect.run, &mut self.buf)?;
        self.priorities.send(&self.buf)?;
        self.updates += 1;
        Ok(())
    }

    fn env_steps(&self) -> u64 {
        self.clock.env_steps
    }

    fn finished_returns(&mut self) -> Vec<f64> {
        Vec::new()
    }

    fn replay(&self) -> Option<&ReplayBuffer> {
        None
    }

    fn eval_reports(&mut self) -> Result<Vec<EvalReport>, TrainError> {
        let mut reports = Vec::new();
        self.eval_reports
            .drain(|b| match EvalReport::decode(b, self.expect.run) {
                Ok(r) => reports.push(r),
                Err(e) => tracing::error!(error = %e, "bad evaluation report dropped"),
            })?;
        Ok(reports)
    }
}

impl ReplayClient {
    /// Takes the replay's newest status; if it comes from a replay that started since the
    /// last one, sends that replay the requests in flight again, under their own numbers (it
    /// drops one it holds already).
    fn follow_status(&mut self, draw: Draw) -> Result<(), TrainError> {
        let mut newest = None;
        self.status
            .drain(|b| match ReplayStatus::decode(b, self.expect.run) {
                Ok(s) => newest = Some(s),
                Err(e) => tracing::error!(error = %e, "bad replay status dropped"),
            })?;
        let Some(status) = newest else {
            return Ok(());
        };
        if !self.clock.follow(&status) {
            return Ok(());
        }
        tracing::warn!(
            inserted = status.inserted,
            requests = self.outstanding,
            "the replay restarted: asking it again for the minibatches in flight"
        );
        self.requests.refresh()?;
        for seq in self.seq - self.outstanding as u64..self.seq {
            self.encode_request(seq, draw);
            self.requests.send(&self.buf)?;
        }
        Ok(())
    }

    /// Request `seq` for one batch, encoded into `buf`.
    fn encode_request(&mut self, seq: u64, draw: Draw) {
        SampleRequest {
            seq,
            batch_size: self.batch_size as u32,
            batches: 1,
            draw,
        }
        .encode(self.expect.run, &mut self.buf);
    }

    /// Counts env steps on from `env_steps`, the run's before this learner started.
    pub fn resume_at(&mut self, env_steps: u64) {
        self.clock.env_steps = env_steps;
    }

    /// Takes a reply's sample as it was decoded: no copy, no conversion.
    fn take(&mut self, r: SampleReply) {
        self.sample = r.sample;
    }
}

/// The run's env steps, from the replay's statuses, across the replay's restarts: a replay
/// that comes back with fewer transitions than were counted (it lost its last flush interval,
/// or all it had without segments) does not move the count back, and a learner resumed from a
/// checkpoint counts on from the checkpoint's steps when the replay has fewer.
#[derive(Debug, Default)]
struct ReplayClock {
    incarnation: Option<u64>,
    /// Env steps counted before the current incarnation that its `inserted` lacks.
    base: u64,
    env_steps: u64,
}

impl ReplayClock {
    /// Takes a status; true if it is the first of a replay that started after the one seen
    /// before it.
    fn follow(&mut self, s: &ReplayStatus) -> bool {
        let before = self.incarnation.replace(s.incarnation);
        if before != Some(s.incarnation) {
            self.base = self.env_steps.saturating_sub(s.inserted);
        }
        self.env_steps = self.env_steps.max(self.base + s.inserted);
        before.is_some_and(|b| b != s.incarnation)
    }
}

/// The newest policy to every actor: the weights service keeps one snapshot and overwrites
/// it, so a slow actor skips versions instead of queueing stale ones.
pub struct Broadcast {
    weights: Sender,
    run: u64,
    buf: Vec<u8>,
    published: Counter,
}

impl WeightSink for Broadcast {
    fn publish(&mut self, agent: &Agent, eval: Option<EvalOrder>) -> Result<(), TrainError> {
        let spec = agent.policy_spec();
        let bytes = agent
            .policy()
            .to_bytes(&spec)
            .map_err(|e| TrainError::Weights(e.to_string()))?;
        WeightSnapshot {
            version: agent.grad_steps,
            config_hash: spec.hash(),
            safetensors: bytes,
            eval,
        }
        .encode(self.run, &mut self.buf);
        self.weights.refresh()?;
        self.weights.send(&self.buf)?;
        self.published.inc(1);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn status(incarnation: u64, inserted: u64) -> ReplayStatus {
        ReplayStatus {
            incarnation,
            inserted,
            size: inserted,
        }
    }

    #[test]
    fn env_steps_never_go_back_when_the_replay_restarts() {
        let mut c = ReplayClock::default();
        assert!(
            !c.follow(&status(7, 100)),
            "the first replay seen is no restart"
        );
        assert!(!c.follow(&status(7, 5100)));
        assert_eq!(c.env_steps, 5100);
        // Back from its segments without its last 100 rows: the count stays, then goes on.
        assert!(c.follow(&status(8, 5000)));
        assert_eq!(c.env_steps, 5100);
        c.follow(&status(8, 5064));
        assert_eq!(c.env_steps, 5164);
        // A status of the same replay that arrives late moves nothing.
        assert!(!c.follow(&status(8, 5010)));
        assert_eq!(c.env_steps, 5164);
        // Back with nothing (persistence off): counted on from where the run was.
        assert!(c.follow(&status(9, 0)));
        c.follow(&status(9, 36));
        assert_eq!(c.env_steps, 5200);
    }

    #[test]
    fn a_resumed_learner_counts_on_from_its_checkpoint_or_the_replay_whichever_is_further() {
        let mut c = ReplayClock {
            env_steps: 3000,
            ..Default::default()
        };
        assert!(
            !c.follow(&status(1, 4200)),
            "the replay lived on: its count"
        );
        assert_eq!(c.env_steps, 4200);
        let mut c = ReplayClock {
            env_steps: 3000,
            ..Default::default()
        };
        c.follow(&status(2, 0));
        c.follow(&status(2, 10));
        assert_eq!(
            c.env_steps, 3010,
            "a replay with nothing: the checkpoint's count"
        );
    }
}
