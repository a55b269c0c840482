//! Names of the services a run opens, on any transport. Every name carries the run id, so two
//! runs on one host (or one zenoh network) never exchange a message; the header's run hash
//! ([`crate::wire::run_hash`]) catches anything that still gets through.

/// A run id: 1–64 characters of `[A-Za-z0-9_-]`, so it is safe in file, service and key names.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub struct RunId(String);

#[derive(Debug, thiserror::Error, PartialEq)]
#[error("run id {0:?} must be 1-64 characters of A-Z, a-z, 0-9, '_' or '-'")]
pub struct BadRunId(pub String);

impl RunId {
    pub fn new(id: &str) -> Result<Self, BadRunId> {
        let ok = (1..=64).contains(&id.len())
            && id
                .bytes()
                .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-');
        if ok {
            Ok(Self(id.to_string()))
        } else {
            Err(BadRunId(id.to_string()))
        }
    }

    /// The run id of a run directory when none is given: its name, reduced to the characters
    /// a run id allows.
    pub fn of_dir(dir: &std::path::Path) -> Self {
        let name = dir
            .canonicalize()
            .ok()
            .and_then(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
            .unwrap_or_default();
        let id: String = name
            .chars()
            .map(|c| {
                if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                    c
                } else {
                    '_'
                }
            })
            .take(64)
            .collect();
        Self(if id.is_empty() { "run".into() } else { id })
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }

    pub fn hash(&self) -> u64 {
        crate::wire::run_hash(&self.0)
    }

    /// The id under which a remote host's weights relay and its actors name their services on
    /// that host: `<run>.host`. No run has it ('.' is not allowed in a run id), so a relay
    /// never mixes with the run's own services where both share a host's shared memory (a
    /// relay beside the learner, a test's network namespaces).
    pub fn host_relay(&self) -> RunId {
        Self(format!("{}.host", self.0))
    }

    /// `apex/<run>/<service>`: transitions, weights, priorities, sample-request, sample-reply,
    /// control.
    pub fn service(&self, service: Service) -> String {
        format!("apex/{}/{}", self.0, service.name())
    }

    /// `apex/<run>/wake-<role>`: the event a role sleeps on until a message for it arrives.
    pub fn wake(&self, role: crate::wire::Role) -> String {
        format!("apex/{}/wake-{}", self.0, role.name())
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Service {
    /// actors → replay: [`crate::wire::TransitionBatch`]
    Transitions,
    /// learner → actors: [`crate::wire::WeightSnapshot`]
    Weights,
    /// learner → replay: [`crate::wire::PriorityUpdate`]
    Priorities,
    /// learner → replay: [`crate::wire::SampleRequest`]
    SampleRequest,
    /// replay → learner: [`crate::wire::SampleReply`]
    SampleReply,
    /// anyone → anyone: [`crate::wire::Hello`], [`crate::wire::Heartbeat`]
    Control,
    /// learner → watchers (the launcher): [`crate::wire::Progress`]
    Progress,
    /// replay → the learner and watchers: [`crate::wire::ReplayStatus`]
    ReplayStatus,
    /// replay → watchers (the launcher): [`crate::wire::ActorEvent`]
    Actors,
    /// replay → actors: [`crate::wire::Stop`], the run is over.
    Stop,
    /// replay → actors: [`crate::wire::Ack`], how far each actor's stream is taken.
    Acks,
    /// remote actor → replay, a question with an answer: a [`crate::wire::Hello`] asks to
    /// join, the answer is the run's [`crate::wire::RunInfo`] or a refusal naming what differs.
    Join,
    /// replay → learner: [`crate::wire::EvalReport`]s of evaluations run on actors, as the
    /// actors sent them (on [`Service::Control`]).
    EvalReports,
}

impl Service {
    pub fn name(self) -> &'static str {
        match self {
            Self::Transitions => "transitions",
            Self::Weights => "weights",
            Self::Priorities => "priorities",
            Self::SampleRequest => "sample-request",
            Self::SampleReply => "sample-reply",
            Self::Control => "control",
            Self::Progress => "progress",
            Self::ReplayStatus => "replay-status",
            Self::Actors => "actors",
            Self::Stop => "stop",
            Self::Acks => "acks",
            Self::Join => "join",
            Self::EvalReports => "eval-reports",
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_carry_the_run_and_bad_ids_are_refused() {
        let run = RunId::new("pendulum_0-a").unwrap();
        assert_eq!(
            run.service(Service::Transitions),
            "apex/pendulum_0-a/transitions"
        );
        assert_eq!(
            run.wake(crate::wire::Role::Learner),
            "apex/pendulum_0-a/wake-learner"
        );
        assert_eq!(
            run.host_relay().service(Service::Weights),
            "apex/pendulum_0-a.host/weights"
        );
        for bad in ["", "a/b", "has space", "dots.are.out", &"x".repeat(65)] {
            assert!(RunId::new(bad).is_err(), "{bad:?}");
        }
    }
}
