//! The bodies of the env protocol's questions and answers (see the module doc for the header).

use super::{Dims, Kind, MAX_TEXT, cut_text, exactly, open, start};
use crate::wire::WireError;
use crate::wire::codec::Reader;

/// [`Kind::Reset`]: every env starts an episode; env `i` is seeded with `seed + i` when a seed
/// is given (gymnasium's `reset(seed=…)`), else each goes on with its own generator. Body:
///
/// | field | type |
/// |---|---|
/// | seeded | u8, 0 or 1 |
/// | seed | u64 (0 when not seeded) |
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Reset {
    pub seed: Option<u64>,
}

impl Reset {
    pub fn encode(&self, seq: u64, buf: &mut Vec<u8>) {
        let mut w = start(buf, Kind::Reset, seq);
        w.u8(self.seed.is_some() as u8);
        w.u64(self.seed.unwrap_or(0));
    }

    pub fn decode(bytes: &[u8]) -> Result<(u64, Self), WireError> {
        let (seq, mut r) = open(bytes, Kind::Reset)?;
        let seeded = r.flags(1, "seeded")?[0] == 1;
        let seed = r.u64("seed")?;
        r.finish()?;
        Ok((
            seq,
            Self {
                seed: seeded.then_some(seed),
            },
        ))
    }
}

/// [`Kind::Step`]: one action per env of a contiguous part of the server's envs, in the
/// env's own bounds, row-major: all of them, or (a server whose spec says `partial_steps`) a
/// part, while another part's step is under way. Body:
///
/// | field | type |
/// |---|---|
/// | first env | u32 |
/// | envs `n` | u32, at least 1; first + n ≤ the server's `num_envs` |
/// | act_dim `a` | u16 |
/// | actions | f32 × `n·a`, finite |
#[derive(Clone, Debug, PartialEq)]
pub struct Step {
    pub first: usize,
    pub actions: Vec<f32>,
}

impl Step {
    /// Encodes the actions of envs `first..` (`n × a`, as `dims` says) into `buf`.
    pub fn encode(
        seq: u64,
        first: usize,
        actions: &[f32],
        dims: &Dims,
        buf: &mut Vec<u8>,
    ) -> Result<(), WireError> {
        let n = actions.len() / dims.act.max(1);
        exactly(actions.len(), n * dims.act, "actions")?;
        part(first, n, dims)?;
        let mut w = start(buf, Kind::Step, seq);
        w.u32(first as u32);
        w.u32(n as u32);
        w.u16(dims.act as u16);
        w.f32s(actions);
        Ok(())
    }

    pub fn decode(bytes: &[u8], dims: &Dims) -> Result<(u64, Self), WireError> {
        let (seq, mut r) = open(bytes, Kind::Step)?;
        let (first, n) = read_part(&mut r, dims)?;
        let a = exactly(r.u16("act_dim")? as usize, dims.act, "act_dim")?;
        let actions = r.finite_f32s(n * a, "actions")?.into_owned();
        r.finish()?;
        Ok((seq, Self { first, actions }))
    }
}

/// Envs `first..first + n` must be a part of the server's envs, `n` at least 1.
fn part(first: usize, n: usize, dims: &Dims) -> Result<(), WireError> {
    if n == 0 {
        return Err(WireError::Insane {
            field: "envs",
            value: 0,
        });
    }
    if first.saturating_add(n) > dims.envs {
        return Err(WireError::Insane {
            field: "first env",
            value: first as u64,
        });
    }
    Ok(())
}

/// A part's first env and count, checked against the server's envs.
fn read_part(r: &mut Reader<'_>, dims: &Dims) -> Result<(usize, usize), WireError> {
    let first = r.u32("first env")? as usize;
    let n = r.u32("envs")? as usize;
    part(first, n, dims)?;
    Ok((first, n))
}

/// [`Kind::Observations`], the answer to a reset: every env's first observation. Body:
///
/// | field | type |
/// |---|---|
/// | envs `n` | u32 |
/// | obs_dim `d` | u16 |
/// | obs | f32 × `n·d`, finite |
#[derive(Clone, Debug, PartialEq)]
pub struct Observations {
    pub obs: Vec<f32>,
}

impl Observations {
    pub fn encode(&self, seq: u64, dims: &Dims, buf: &mut Vec<u8>) -> Result<(), WireError> {
        exactly(self.obs.len(), dims.envs * dims.obs, "obs")?;
        let mut w = start(buf, Kind::Observations, seq);
        w.u32(dims.envs as u32);
        w.u16(dims.obs as u16);
        w.f32s(&self.obs);
        Ok(())
    }

    pub fn decode(bytes: &[u8], dims: &Dims) -> Result<(u64, Self), WireError> {
        let (seq, mut r) = open(bytes, Kind::Observations)?;
        let n = exactly(r.u32("envs")? as usize, dims.envs, "envs")?;
        let d = exactly(r.u16("obs_dim")? as usize, dims.obs, "obs_dim")?;
        let obs = r.finite_f32s(n * d, "obs")?.into_owned();
        r.finish()?;
        Ok((seq, Self { obs }))
    }
}

/// How one env's step went.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum Status {
    /// A transition.
    Ok = 0,
    /// The step raised, or returned NaN or a wrong shape: no transition; the episode is over
    /// and the env was reset.
    Failed = 1,
    /// The env ended the episode for safety (`info["safety_stop"]`): a truncation.
    SafetyStop = 2,
}

/// Why env `env`'s step failed, at step `step` of its episode.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct EnvFailure {
    pub env: u32,
    pub step: u64,
    pub message: String,
}

/// [`Kind::Stepped`], the answer to a step: the envs it stepped. Body:
///
/// | field | type |
/// |---|---|
/// | first env | u32, the step's |
/// | envs `n` | u32, the step's |
/// | obs_dim `d`, terms `k` | u16, u16 |
/// | obs | f32 × `n·d`: what each env acts on next (a new episode's first where one ended) |
/// | next_obs | f32 × `n·d`: where each transition ends (the final observation where one ended) |
/// | reward | f32 × `n` |
/// | terms | f32 × `n·k`: each env's reward terms, in the spec's order |
/// | terminated, truncated | u8 × `n` each, 0 or 1 |
/// | status | u8 × `n`, a [`Status`] |
/// | failures | u32 count, then per failure: u32 env, u64 step, u32 length + UTF-8 message |
///
/// One failure per [`Status::Failed`] row, in env order, naming the env by its index among
/// all the server's; a failed row is neither terminated nor truncated (it is no transition),
/// a safety stop is truncated.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Stepped {
    pub first: usize,
    pub obs: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub reward: Vec<f32>,
    pub terms: Vec<f32>,
    pub terminated: Vec<u8>,
    pub truncated: Vec<u8>,
    pub status: Vec<Status>,
    pub failures: Vec<EnvFailure>,
}

impl Stepped {
    pub fn encode(&self, seq: u64, dims: &Dims, buf: &mut Vec<u8>) -> Result<(), WireError> {
        let (n, d, k) = (self.reward.len(), dims.obs, dims.terms);
        part(self.first, n, dims)?;
        exactly(self.obs.len(), n * d, "obs")?;
        exactly(self.next_obs.len(), n * d, "next_obs")?;
        exactly(self.terms.len(), n * k, "terms")?;
        exactly(self.terminated.len(), n, "terminated")?;
        exactly(self.truncated.len(), n, "truncated")?;
        exactly(self.status.len(), n, "status")?;
        let mut w = start(buf, Kind::Stepped, seq);
        w.u32(self.first as u32);
        w.u32(n as u32);
        w.u16(d as u16);
        w.u16(k as u16);
        for column in [&self.obs, &self.next_obs, &self.reward, &self.terms] {
            w.f32s(column);
        }
        w.bytes(&self.terminated);
        w.bytes(&self.truncated);
        for s in &self.status {
            w.u8(*s as u8);
        }
        w.u32(self.failures.len() as u32);
        for f in &self.failures {
            w.u32(f.env);
            w.u64(f.step);
            w.text(cut_text(&f.message, MAX_TEXT));
        }
        Ok(())
    }

    pub fn decode(bytes: &[u8], dims: &Dims) -> Result<(u64, Self), WireError> {
        let (seq, mut r) = open(bytes, Kind::Stepped)?;
        let (first, n) = read_part(&mut r, dims)?;
        let d = exactly(r.u16("obs_dim")? as usize, dims.obs, "obs_dim")?;
        let k = exactly(r.u16("terms")? as usize, dims.terms, "terms")?;
        let mut column = |len, field| r.finite_f32s(len, field).map(|c| c.into_owned());
        let (obs, next_obs) = (column(n * d, "obs")?, column(n * d, "next_obs")?);
        let (reward, terms) = (column(n, "reward")?, column(n * k, "terms")?);
        let terminated = r.flags(n, "terminated")?.to_vec();
        let truncated = r.flags(n, "truncated")?.to_vec();
        let status = statuses(&mut r, n)?;
        let failures = failures(&mut r, first, &status)?;
        r.finish()?;
        for (i, s) in status.iter().enumerate() {
            let ended = (terminated[i], truncated[i]);
            let consistent = match s {
                Status::Ok => true,
                Status::Failed => ended == (0, 0),
                Status::SafetyStop => ended.1 == 1,
            };
            if !consistent {
                return Err(WireError::Insane {
                    field: "status",
                    value: i as u64,
                });
            }
        }
        Ok((
            seq,
            Self {
                first,
                obs,
                next_obs,
                reward,
                terms,
                terminated,
                truncated,
                status,
                failures,
            },
        ))
    }
}

fn statuses(r: &mut Reader<'_>, n: usize) -> Result<Vec<Status>, WireError> {
    let raw = r.take(n, "status")?;
    raw.iter()
        .enumerate()
        .map(|(index, &b)| match b {
            0 => Ok(Status::Ok),
            1 => Ok(Status::Failed),
            2 => Ok(Status::SafetyStop),
            value => Err(WireError::BadFlag {
                field: "status",
                index,
                value,
            }),
        })
        .collect()
}

/// The failures section: one per failed row, in env order.
fn failures(
    r: &mut Reader<'_>,
    first: usize,
    status: &[Status],
) -> Result<Vec<EnvFailure>, WireError> {
    let failed: Vec<u32> = (0..status.len())
        .filter(|&i| status[i] == Status::Failed)
        .map(|i| (first + i) as u32)
        .collect();
    exactly(r.u32("failures")? as usize, failed.len(), "failures")?;
    failed
        .iter()
        .map(|&want| {
            let env = r.u32("failure env")?;
            if env != want {
                return Err(WireError::Insane {
                    field: "failure env",
                    value: env as u64,
                });
            }
            let step = r.u64("failure step")?;
            let message = r.text("failure message", MAX_TEXT)?;
            Ok(EnvFailure { env, step, message })
        })
        .collect()
}
