//! The wire format of every message between apex processes, independent of the transport
//! (iceoryx2 on one host, zenoh across hosts carry the same bytes).
//!
//! Every message starts with a 32-byte header, little-endian:
//!
//! | offset | size | field |
//! |---|---|---|
//! | 0 | 4 | magic `APXW` |
//! | 4 | 2 | format version ([`VERSION`]) |
//! | 6 | 1 | [`Kind`] |
//! | 7 | 1 | reserved, 0 |
//! | 8 | 8 | run id hash ([`run_hash`]): messages of another run are refused |
//! | 16 | 4 | sender id (actor id; 0 for the learner and the replay) |
//! | 20 | 4 | reserved, 0 |
//! | 24 | 8 | sequence number, per sender and service, from 0 |
//!
//! The body layout of each kind is documented on its type. Decoding checks the header, that the
//! length is exactly what the body declares, dims against the run, counts against limits, that
//! every float is finite and every flag 0 or 1; it returns a [`WireError`] and never panics.

pub(crate) mod codec;
mod control;
mod eval;
mod join;
mod priorities;
mod progress;
mod sample;
mod transitions;
mod weights;

pub use control::{
    ActorChange, ActorEvent, Heartbeat, Hello, MAX_HOST, MAX_SPEC_JSON, Role, hostname,
};
pub use eval::{EvalOrder, EvalReport, MAX_EVAL_EPISODES};
pub use join::{IN_USE, RunInfo, Stop};
pub use priorities::PriorityUpdate;
pub use progress::{Progress, ReplayStatus};
pub use sample::{SampleReply, SampleReplyRef, SampleRequest};
pub use transitions::{Ack, TransitionBatch, TransitionView};
pub use weights::{WeightSnapshot, WeightView};

use codec::{Reader, Writer};

pub const MAGIC: [u8; 4] = *b"APXW";
/// 2: [`Hello`] carries the network spec hash, [`PriorityUpdate`] the learner's grad step;
/// [`Progress`] is new. 3: [`RunInfo`], [`Stop`] and [`Ack`] are new (actors on other hosts),
/// a [`TransitionBatch`] names its stream. 4: a [`Heartbeat`] reports its link (round trip,
/// bytes, spool, reconnects), an [`Ack`] echoes the heartbeat's clock, a [`Hello`] names its
/// host; [`ActorEvent`] is new. 5: a [`SampleRequest`] says what the batch is for (its
/// [`crate::Draw`]). 6: [`ReplayStatus`] is new and carries the run's env steps, which a
/// [`SampleReply`] no longer does; an [`Ack`] asks for a resend with a flag instead of a
/// `seen` count. 7: a [`WeightSnapshot`] may carry an [`EvalOrder`], an [`Ack`] names the
/// actor that evaluates, [`EvalReport`] is new (evaluations where the env is), a [`Hello`]
/// may bring the actor's env spec (an env served where the actor is).
pub const VERSION: u16 = 7;
pub const HEADER_LEN: usize = 32;

/// Largest count of rows any message may declare; a bigger one is refused before allocating.
pub const MAX_ROWS: usize = 1 << 20;
/// Most rows of one transition batch an actor sends (its flush size plus one step of its envs):
/// what a run's router makes room for ([`TransitionBatch::encoded_len`]).
pub const MAX_BATCH_ROWS: usize = 1 << 14;
/// Largest weight snapshot accepted (1 GiB).
pub const MAX_WEIGHT_BYTES: usize = 1 << 30;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum Kind {
    Transitions = 1,
    Weights = 2,
    Priorities = 3,
    SampleRequest = 4,
    SampleReply = 5,
    Hello = 6,
    Heartbeat = 7,
    Progress = 8,
    RunInfo = 9,
    Stop = 10,
    Ack = 11,
    ActorEvent = 12,
    ReplayStatus = 13,
    EvalReport = 14,
}

impl Kind {
    fn from_u8(v: u8) -> Option<Self> {
        Some(match v {
            1 => Self::Transitions,
            2 => Self::Weights,
            3 => Self::Priorities,
            4 => Self::SampleRequest,
            5 => Self::SampleReply,
            6 => Self::Hello,
            7 => Self::Heartbeat,
            8 => Self::Progress,
            9 => Self::RunInfo,
            10 => Self::Stop,
            11 => Self::Ack,
            12 => Self::ActorEvent,
            13 => Self::ReplayStatus,
            14 => Self::EvalReport,
            _ => return None,
        })
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum WireError {
    #[error("truncated message: {field} needs {need} bytes, message has {have}")]
    Truncated {
        field: &'static str,
        need: usize,
        have: usize,
    },
    #[error("not an apex message (magic {0:02x?})")]
    BadMagic([u8; 4]),
    #[error("protocol version {got}, this build speaks {speaks}")]
    Version { got: u16, speaks: u16 },
    #[error("unknown message kind {0}")]
    UnknownKind(u8),
    #[error("expected a {expected:?} message, got {got:?}")]
    WrongKind { expected: Kind, got: Kind },
    #[error("expected an env protocol {expected:?} message, got {got:?}")]
    WrongEnvKind {
        expected: crate::env_protocol::Kind,
        got: crate::env_protocol::Kind,
    },
    #[error("the env server's spec is refused: {0}")]
    BadSpec(String),
    #[error("message belongs to another run (run hash {got:#x}, this run {expected:#x})")]
    WrongRun { expected: u64, got: u64 },
    #[error("{field} is {got}, this run has {expected}")]
    WrongDim {
        field: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("{field} = {value} is out of range")]
    Insane { field: &'static str, value: u64 },
    #[error("{field} holds a non-finite value at row-major index {index}")]
    NotFinite { field: &'static str, index: usize },
    #[error("{field}[{index}] is negative")]
    Negative { field: &'static str, index: usize },
    #[error(
        "{what} differ from this run's (hash {got:#x}, this run {expected:#x}): the sender was started with another config or build"
    )]
    OtherSpec {
        what: &'static str,
        expected: u64,
        got: u64,
    },
    #[error("{field}[{index}] = {value}, a flag must be 0 or 1")]
    BadFlag {
        field: &'static str,
        index: usize,
        value: u8,
    },
    #[error("{field} has {got} entries, expected {expected}")]
    Mismatch {
        field: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("message is {got} bytes, its header and counts say {expected}")]
    TrailingBytes { expected: usize, got: usize },
    #[error("{field} is not UTF-8 text")]
    NotText { field: &'static str },
}

impl WireError {
    /// A short stable name of the problem, for metric labels (`rejected_total{reason=…}`).
    pub fn reason(&self) -> &'static str {
        match self {
            Self::Truncated { .. } => "truncated",
            Self::BadMagic(_) => "bad_magic",
            Self::Version { .. } => "version",
            Self::UnknownKind(_) => "unknown_kind",
            Self::WrongKind { .. } | Self::WrongEnvKind { .. } => "wrong_kind",
            Self::BadSpec(_) => "bad_spec",
            Self::WrongRun { .. } => "wrong_run",
            Self::WrongDim { .. } => "wrong_dim",
            Self::Insane { .. } => "out_of_range",
            Self::NotFinite { .. } => "not_finite",
            Self::Negative { .. } => "negative",
            Self::OtherSpec { .. } => "other_spec",
            Self::BadFlag { .. } => "bad_flag",
            Self::Mismatch { .. } => "mismatch",
            Self::TrailingBytes { .. } => "length",
            Self::NotText { .. } => "not_text",
        }
    }
}

/// FNV-1a of the run id: a cheap, stable tag that keeps two runs on one host apart.
pub fn run_hash(run_id: &str) -> u64 {
    crate::fnv1a(run_id.as_bytes())
}

/// The message header.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Header {
    pub kind: Kind,
    pub run: u64,
    pub sender: u32,
    pub seq: u64,
}

impl Header {
    /// Writes `seq` into an encoded message's header (offset 24), for a sender that numbers a
    /// message only when it sends it.
    pub fn restamp(bytes: &mut [u8], seq: u64) {
        if let Some(field) = bytes.get_mut(24..32) {
            field.copy_from_slice(&seq.to_le_bytes());
        }
    }

    fn write(&self, w: &mut Writer) {
        w.bytes(&MAGIC);
        w.u16(VERSION);
        w.u8(self.kind as u8);
        w.u8(0);
        w.u64(self.run);
        w.u32(self.sender);
        w.u32(0);
        w.u64(self.seq);
    }

    /// Reads and checks the header of any message.
    pub fn peek(bytes: &[u8]) -> Result<Self, WireError> {
        let mut r = Reader::new(bytes, 0);
        let k = r.preamble(MAGIC, VERSION)?;
        let kind = Kind::from_u8(k).ok_or(WireError::UnknownKind(k))?;
        let run = r.u64("run")?;
        let sender = r.u32("sender")?;
        r.u32("reserved")?;
        let seq = r.u64("seq")?;
        Ok(Self {
            kind,
            run,
            sender,
            seq,
        })
    }
}

/// What a receiver knows about its run, to check messages against.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Expect {
    pub run: u64,
    pub obs_dim: usize,
    pub act_dim: usize,
}

/// Checks the header for `kind` and this run; returns it and a reader at the body.
fn open<'a>(bytes: &'a [u8], kind: Kind, run: u64) -> Result<(Header, Reader<'a>), WireError> {
    let h = Header::peek(bytes)?;
    if h.kind != kind {
        return Err(WireError::WrongKind {
            expected: kind,
            got: h.kind,
        });
    }
    if h.run != run {
        return Err(WireError::WrongRun {
            expected: run,
            got: h.run,
        });
    }
    Ok((h, Reader::new(bytes, HEADER_LEN)))
}

fn start<'a>(buf: &'a mut Vec<u8>, header: &Header) -> Writer<'a> {
    buf.clear();
    let mut w = Writer { buf };
    header.write(&mut w);
    w
}

/// A sender's columns must agree with the row count and dims, so it cannot emit what a
/// receiver would refuse: `(field, expected length, actual length)`.
fn check_columns(columns: &[(&'static str, usize, usize)]) -> Result<(), WireError> {
    match columns.iter().find(|(_, expected, got)| expected != got) {
        Some(&(field, expected, got)) => Err(WireError::Mismatch {
            field,
            expected,
            got,
        }),
        None => Ok(()),
    }
}

fn count(v: u32, field: &'static str) -> Result<usize, WireError> {
    let n = v as usize;
    if n == 0 || n > MAX_ROWS {
        return Err(WireError::Insane {
            field,
            value: v as u64,
        });
    }
    Ok(n)
}

fn dim(got: u16, expected: usize, field: &'static str) -> Result<usize, WireError> {
    if got as usize != expected {
        return Err(WireError::WrongDim {
            field,
            expected,
            got: got as usize,
        });
    }
    Ok(expected)
}

#[cfg(test)]
mod fuzz;
#[cfg(test)]
pub(crate) mod tests;
