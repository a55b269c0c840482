//! The env protocol: how an apex actor drives an environment that runs in a process of its own
//! (a Python simulator, a real robot behind ROS), served by `apex_env.serve` (the Python
//! package in `python/`). One server holds the `N` envs of one actor and steps them as a batch;
//! the actor asks, the server answers. Its own protocol, apart from the run's [`crate::wire`]:
//! a server belongs to no run, and is written in another language.
//!
//! Every message starts with a 16-byte header, little-endian:
//!
//! | offset | size | field |
//! |---|---|---|
//! | 0 | 4 | magic `APXE` |
//! | 4 | 2 | protocol version ([`VERSION`]) |
//! | 6 | 1 | [`Kind`] |
//! | 7 | 1 | reserved, 0 |
//! | 8 | 8 | `seq`: the question's number; its answer carries the same |
//!
//! | question (actor → server) | body | answer (server → actor) |
//! |---|---|---|
//! | [`Kind::SpecRequest`] | empty | [`Kind::Spec`]: [`ServedSpec`] as JSON text (u32 length + UTF-8) |
//! | [`Kind::Reset`] | [`Reset`] | [`Kind::Observations`] ([`Observations`]) |
//! | [`Kind::Step`] | [`Step`] | [`Kind::Stepped`] ([`Stepped`]) |
//!
//! A server answers its questions in the order they came; an actor may have two steps (of two
//! parts of the envs) under way at once.
//!
//! Any question may be answered with [`Kind::Failure`] instead: the server could not serve
//! it at all (a reset that raised), with its reason as text.
//!
//! The semantics are gymnasium's: `terminated` (an MDP end: no bootstrap) apart from
//! `truncated` (a time limit or a safety stop: bootstrap from `next_obs`); an env whose
//! episode ends is reset by the server in the same step, its `obs` row then holds the new
//! episode's first observation while `next_obs` keeps the final one (gymnasium's same-step
//! autoreset, and what [`crate::Transitions`] store). An env whose step failed (it raised, or
//! returned NaN or a wrong shape) has status [`Status::Failed`]: no transition, its episode is
//! over, the server reset it, and an [`EnvFailure`] says which env, at which step, and why.
//!
//! Decoding checks the header, the exact length, the dims against the server's spec, that
//! every float is finite and every flag and status in range; it returns a [`WireError`] and
//! never panics. The Python package's `apex_env/protocol.py` implements the same layout; the
//! cross-process test `env_bridge` fails when the two drift.

pub mod examples;
mod messages;
#[cfg(test)]
mod tests;

pub use messages::{EnvFailure, Observations, Reset, Status, Step, Stepped};

use crate::wire::WireError;
use crate::wire::codec::{Reader, Writer};
use crate::{BoxSpace, RunSpec, SpecError};
use serde::{Deserialize, Serialize};

pub const MAGIC: [u8; 4] = *b"APXE";
/// 2: a step may be of a part of the server's envs ([`Step::first`]).
pub const VERSION: u16 = 2;
pub const HEADER_LEN: usize = 16;
/// Most envs one server may hold.
pub const MAX_ENVS: usize = 4096;
/// Most reward terms a step may report.
pub const MAX_TERMS: usize = 64;
/// Longest failure text (bytes); a server cuts longer ones.
pub const MAX_TEXT: usize = 4096;
/// Longest spec (bytes of JSON).
pub const MAX_SPEC: usize = 1 << 20;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum Kind {
    SpecRequest = 1,
    Spec = 2,
    Reset = 3,
    Step = 4,
    Observations = 5,
    Stepped = 6,
    Failure = 7,
}

impl Kind {
    fn from_u8(v: u8) -> Option<Self> {
        Some(match v {
            1 => Self::SpecRequest,
            2 => Self::Spec,
            3 => Self::Reset,
            4 => Self::Step,
            5 => Self::Observations,
            6 => Self::Stepped,
            7 => Self::Failure,
            _ => return None,
        })
    }
}

/// Reads and checks the header of any env protocol message: its kind and `seq`.
pub fn peek(bytes: &[u8]) -> Result<(Kind, u64), WireError> {
    let mut r = Reader::new(bytes, 0);
    let k = r.preamble(MAGIC, VERSION)?;
    let kind = Kind::from_u8(k).ok_or(WireError::UnknownKind(k))?;
    Ok((kind, r.u64("seq")?))
}

/// Checks the header for `kind`; returns `seq` and a reader at the body.
fn open(bytes: &[u8], kind: Kind) -> Result<(u64, Reader<'_>), WireError> {
    let (got, seq) = peek(bytes)?;
    if got != kind {
        return Err(WireError::WrongEnvKind {
            expected: kind,
            got,
        });
    }
    Ok((seq, Reader::new(bytes, HEADER_LEN)))
}

fn start<'a>(buf: &'a mut Vec<u8>, kind: Kind, seq: u64) -> Writer<'a> {
    buf.clear();
    let mut w = Writer { buf };
    w.bytes(&MAGIC);
    w.u16(VERSION);
    w.u8(kind as u8);
    w.u8(0);
    w.u64(seq);
    w
}

/// A question without a body ([`Kind::SpecRequest`]).
pub fn encode_spec_request(seq: u64, buf: &mut Vec<u8>) {
    start(buf, Kind::SpecRequest, seq);
}

pub fn decode_spec_request(bytes: &[u8]) -> Result<u64, WireError> {
    let (seq, r) = open(bytes, Kind::SpecRequest)?;
    r.finish()?;
    Ok(seq)
}

/// A [`Kind::Failure`] answer: the server could not serve question `seq`.
pub fn encode_failure(seq: u64, message: &str, buf: &mut Vec<u8>) {
    let cut = cut_text(message, MAX_TEXT);
    start(buf, Kind::Failure, seq).text(cut);
}

pub fn decode_failure(bytes: &[u8]) -> Result<(u64, String), WireError> {
    let (seq, mut r) = open(bytes, Kind::Failure)?;
    let text = r.text("message", MAX_TEXT)?;
    r.finish()?;
    Ok((seq, text))
}

/// The longest prefix of `s` of at most `max` bytes that ends on a character boundary.
fn cut_text(s: &str, max: usize) -> &str {
    let mut end = s.len().min(max);
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    &s[..end]
}

/// What a server serves: the answer to [`Kind::SpecRequest`], as JSON. Bounds follow
/// [`BoxSpace`]'s file form (`"inf"`, `"-inf"` for infinite ones).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServedSpec {
    /// The protocol version the server speaks ([`VERSION`]).
    pub protocol: u16,
    /// What the server says it serves (a gymnasium id, a robot): shown in logs, not compared.
    pub description: String,
    /// Envs the server holds: one actor steps them all, as a batch.
    pub num_envs: usize,
    pub observation_space: BoxSpace,
    pub action_space: BoxSpace,
    /// gymnasium's `max_episode_steps`: the server truncates there.
    pub max_episode_steps: usize,
    /// Names of the reward terms each step reports (`info["reward_<name>"]`), in order.
    #[serde(default)]
    pub reward_terms: Vec<String>,
    /// The observation dims OFENet should predict (`None`: all).
    #[serde(default)]
    pub aux_target_dims: Option<Vec<usize>>,
    /// Whether the server steps a part of its envs on its own ([`Step::first`]): the actor
    /// then steps them in two halves, each half's step under way while it computes the other's
    /// actions. A `gymnasium.vector` env steps all its envs at once: `false`.
    #[serde(default)]
    pub partial_steps: bool,
    /// The server's process: an actor that waits for an answer checks that it still lives.
    pub pid: u32,
}

impl ServedSpec {
    /// The run spec of a run on this env, whose id is `env_id` (`ext:NAME`).
    pub fn run_spec(&self, env_id: &str) -> RunSpec {
        RunSpec {
            env_id: env_id.to_string(),
            observation_space: self.observation_space.clone(),
            action_space: self.action_space.clone(),
            max_episode_steps: self.max_episode_steps,
            aux_target_dims: self.aux_target_dims.clone(),
        }
    }

    /// The answer's text, decoded and checked: a spec no env could have is refused with the
    /// field.
    pub fn from_json(text: &str) -> Result<Self, SpecError> {
        let err = |field: &str, reason: String| SpecError {
            field: field.to_string(),
            reason,
        };
        let spec: Self = serde_json::from_str(text).map_err(|e| err("spec", e.to_string()))?;
        if spec.protocol != VERSION {
            return Err(err(
                "protocol",
                format!("is {}, this build speaks {VERSION}", spec.protocol),
            ));
        }
        if !(1..=MAX_ENVS).contains(&spec.num_envs) {
            return Err(err(
                "num_envs",
                format!("{} is not in 1..={MAX_ENVS}", spec.num_envs),
            ));
        }
        if spec.reward_terms.len() > MAX_TERMS {
            return Err(err("reward_terms", format!("more than {MAX_TERMS}")));
        }
        spec.run_spec("ext:check").validate()?;
        Ok(spec)
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string(self).unwrap_or_default()
    }
}

/// A [`Kind::Spec`] answer.
pub fn encode_spec(seq: u64, spec: &ServedSpec, buf: &mut Vec<u8>) {
    start(buf, Kind::Spec, seq).text(&spec.to_json());
}

/// A [`Kind::Spec`] answer, decoded and checked.
pub fn decode_spec(bytes: &[u8]) -> Result<(u64, ServedSpec), WireError> {
    let (seq, mut r) = open(bytes, Kind::Spec)?;
    let text = r.text("spec", MAX_SPEC)?;
    r.finish()?;
    let spec = ServedSpec::from_json(&text).map_err(|e| WireError::BadSpec(e.to_string()))?;
    Ok((seq, spec))
}

/// The sizes an answer is checked against: the server's spec.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Dims {
    pub envs: usize,
    pub obs: usize,
    pub act: usize,
    pub terms: usize,
}

impl From<&ServedSpec> for Dims {
    fn from(s: &ServedSpec) -> Self {
        Self {
            envs: s.num_envs,
            obs: s.observation_space.dim(),
            act: s.action_space.dim(),
            terms: s.reward_terms.len(),
        }
    }
}

/// `got` must be `expected`.
fn exactly(got: usize, expected: usize, field: &'static str) -> Result<usize, WireError> {
    if got != expected {
        return Err(WireError::WrongDim {
            field,
            expected,
            got,
        });
    }
    Ok(got)
}
