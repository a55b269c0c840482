use super::{Expect, Header, Kind, Reader, WireError, check_columns, count, dim, open, start};
use crate::Transitions;
use std::borrow::Cow;

/// A batch of transitions from one actor, columnar, as it is sent. Body after the header:
///
/// | field | type |
/// |---|---|
/// | count `n` | u32, 1..=[`MAX_ROWS`](super::MAX_ROWS) |
/// | obs_dim `d`, act_dim `a` | u16, u16 (must match the run) |
/// | flags | u32: bit 0 = priorities present |
/// | stream | u32: the sender's stream (new at every process start) |
/// | obs, action, reward, next_obs | f32 × `n·d`, `n·a`, `n`, `n·d` |
/// | priority | f32 × `n`, only when flagged; finite, ≥ 0 |
/// | terminated, truncated | u8 × `n` each, 0 or 1 |
///
/// The header's `seq` numbers the batches of one stream from 0. The replay takes them in order
/// only, acknowledges how far it got ([`Ack`]), and drops a repeat or a batch past a gap;
/// the sender re-sends what was not acknowledged, so a batch lost on a link is sent again and
/// none is inserted twice.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TransitionBatch<'a> {
    pub actor: u32,
    pub stream: u32,
    /// The batch's number in its stream.
    pub seq: u64,
    pub rows: Transitions<'a>,
    /// Initial priorities (raw |TD error|); without them the replay uses its largest.
    pub priority: Option<&'a [f32]>,
}

impl TransitionBatch<'_> {
    /// The encoded length of a batch of `n` rows with priorities: the most a batch of `n`
    /// rows takes on the wire.
    pub fn encoded_len(n: usize, obs_dim: usize, act_dim: usize) -> usize {
        super::HEADER_LEN + 16 + 4 * n * (2 * obs_dim + act_dim + 2) + 2 * n
    }

    /// Encodes into `buf` (cleared first). The column lengths must agree with the row count and
    /// the dims; a mismatch is an error, so a sender cannot emit what a receiver would refuse.
    pub fn encode(
        &self,
        run: u64,
        obs_dim: usize,
        act_dim: usize,
        buf: &mut Vec<u8>,
    ) -> Result<(), WireError> {
        let rows = &self.rows;
        let n = rows.len();
        let priority = ("priority", n, self.priority.map_or(n, <[f32]>::len));
        let shape = rows.mismatch(obs_dim, act_dim).unwrap_or(priority);
        check_columns(&[shape])?;
        let header = Header {
            kind: Kind::Transitions,
            run,
            sender: self.actor,
            seq: self.seq,
        };
        let mut w = start(buf, &header);
        w.u32(n as u32);
        w.u16(obs_dim as u16);
        w.u16(act_dim as u16);
        w.u32(self.priority.is_some() as u32);
        w.u32(self.stream);
        w.f32s(rows.obs);
        w.f32s(rows.action);
        w.f32s(rows.reward);
        w.f32s(rows.next_obs);
        if let Some(p) = self.priority {
            w.f32s(p);
        }
        w.bytes(rows.terminated);
        w.bytes(rows.truncated);
        Ok(())
    }

    /// The row count an encoded batch declares (0 if it is too short to say), without
    /// validating it: for a sender that keeps its own encoded batches.
    pub fn rows_in(encoded: &[u8]) -> usize {
        encoded
            .get(super::HEADER_LEN..super::HEADER_LEN + 4)
            .map_or(0, |b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize)
    }

    /// Validates a batch and reads it in place: columns borrow `bytes` where they are aligned
    /// for f32 (as messages in shared memory are), and are copied only where not. Every value
    /// is checked (finite floats, 0/1 flags, non-negative priorities), so a [`TransitionView`]
    /// is known good.
    pub fn view<'a>(bytes: &'a [u8], expect: &Expect) -> Result<TransitionView<'a>, WireError> {
        let (h, mut r) = open(bytes, Kind::Transitions, expect.run)?;
        let n = count(r.u32("count")?, "count")?;
        let d = dim(r.u16("obs_dim")?, expect.obs_dim, "obs_dim")?;
        let a = dim(r.u16("act_dim")?, expect.act_dim, "act_dim")?;
        let flags = r.u32("flags")?;
        if flags > 1 {
            return Err(WireError::Insane {
                field: "flags",
                value: flags as u64,
            });
        }
        let stream = r.u32("stream")?;
        // The exact length is known now: refuse before reading (and allocating) anything.
        let need = super::HEADER_LEN + 16 + n * (4 * (2 * d + a + 1 + flags as usize) + 2);
        if bytes.len() != need {
            return Err(WireError::TrailingBytes {
                expected: need,
                got: bytes.len(),
            });
        }
        let view = read_columns(&mut r, (n, d, a), flags == 1, (h.sender, stream, h.seq))?;
        r.finish()?;
        Ok(view)
    }
}

/// The columns of `n` rows of dims `(d, a)`, as a batch's body lays them out after its fixed
/// fields, each value checked.
fn read_columns<'a>(
    r: &mut Reader<'a>,
    (n, d, a): (usize, usize, usize),
    priority: bool,
    (actor, stream, seq): (u32, u32, u64),
) -> Result<TransitionView<'a>, WireError> {
    let obs = r.finite_f32s(n * d, "obs")?;
    let action = r.finite_f32s(n * a, "action")?;
    let reward = r.finite_f32s(n, "reward")?;
    let next_obs = r.finite_f32s(n * d, "next_obs")?;
    let priority = match priority {
        true => {
            let p = r.finite_f32s(n, "priority")?;
            if let Some(index) = p.iter().position(|&x| x < 0.0) {
                return Err(WireError::Negative {
                    field: "priority",
                    index,
                });
            }
            Some(p)
        }
        false => None,
    };
    let terminated = r.flags(n, "terminated")?;
    let truncated = r.flags(n, "truncated")?;
    Ok(TransitionView {
        actor,
        stream,
        seq,
        obs,
        action,
        reward,
        next_obs,
        terminated,
        truncated,
        priority,
    })
}

/// A [`TransitionBatch`] that [`TransitionBatch::view`] validated, read in place. Only the
/// decoder makes one, so a consumer may skip the value checks.
#[derive(Clone, Debug, PartialEq)]
pub struct TransitionView<'a> {
    actor: u32,
    stream: u32,
    seq: u64,
    obs: Cow<'a, [f32]>,
    action: Cow<'a, [f32]>,
    reward: Cow<'a, [f32]>,
    next_obs: Cow<'a, [f32]>,
    terminated: &'a [u8],
    truncated: &'a [u8],
    priority: Option<Cow<'a, [f32]>>,
}

impl<'a> TransitionView<'a> {
    /// The same columns in another container (the replay's segment files, whose records keep
    /// them in this layout): `bytes` holds exactly `n` rows of dims `(obs_dim, act_dim)`,
    /// checked as [`TransitionBatch::view`] checks a message's; `(actor, stream, seq)` are the
    /// container's.
    pub fn columns(
        bytes: &'a [u8],
        (n, obs_dim, act_dim): (usize, usize, usize),
        priority: bool,
        id: (u32, u32, u64),
    ) -> Result<Self, WireError> {
        let mut r = Reader::new(bytes, 0);
        let view = read_columns(&mut r, (n, obs_dim, act_dim), priority, id)?;
        r.finish()?;
        Ok(view)
    }
}

impl TransitionView<'_> {
    /// The batch as it was sent.
    pub fn batch(&self) -> TransitionBatch<'_> {
        TransitionBatch {
            actor: self.actor,
            stream: self.stream,
            seq: self.seq,
            rows: Transitions {
                obs: &self.obs,
                action: &self.action,
                reward: &self.reward,
                next_obs: &self.next_obs,
                terminated: self.terminated,
                truncated: self.truncated,
            },
            priority: self.priority.as_deref(),
        }
    }

    pub fn len(&self) -> usize {
        self.reward.len()
    }

    pub fn is_empty(&self) -> bool {
        self.reward.is_empty()
    }

    /// Whether the f32 columns were read in place (the message was aligned) rather than copied.
    pub fn borrowed(&self) -> bool {
        matches!(self.obs, Cow::Borrowed(_))
    }
}

/// Replay → one actor's stream: every batch before `next` is taken (inserted, or refused for
/// good), so the sender may forget them; `resend` asks it to send again from `next` what it
/// still holds (a batch was lost on the way, or the replay restarted and lost what it took in
/// its last flush interval). Sent when the stream moves, on each heartbeat, and about once a
/// second without: silence means the link is down. `echo` is the `sent_us` of the actor's
/// newest heartbeat (0: none yet), which times the round trip on the actor's own clock;
/// `evaluates` names the actor that runs the evaluations the learner orders while they run
/// where the env is (one at a time: the lowest id whose link is up). Body: stream u32, flags
/// u32 (bit 0: resend, bit 1: evaluates), next u64, echo u64; the header's sender is the
/// actor addressed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Ack {
    pub actor: u32,
    pub stream: u32,
    pub next: u64,
    pub resend: bool,
    pub echo: u64,
    pub evaluates: bool,
}

impl Ack {
    pub fn encode(&self, run: u64, buf: &mut Vec<u8>) {
        let header = Header {
            kind: Kind::Ack,
            run,
            sender: self.actor,
            seq: 0,
        };
        let mut w = start(buf, &header);
        w.u32(self.stream);
        w.u32(self.resend as u32 | (self.evaluates as u32) << 1);
        w.u64(self.next);
        w.u64(self.echo);
    }

    pub fn decode(bytes: &[u8], run: u64) -> Result<Self, WireError> {
        let (h, mut r) = open(bytes, Kind::Ack, run)?;
        let stream = r.u32("stream")?;
        let flags = r.u32("flags")?;
        if flags > 3 {
            return Err(WireError::Insane {
                field: "flags",
                value: flags as u64,
            });
        }
        let next = r.u64("next")?;
        let echo = r.u64("echo")?;
        r.finish()?;
        Ok(Self {
            actor: h.sender,
            stream,
            next,
            resend: flags & 1 == 1,
            echo,
            evaluates: flags & 2 == 2,
        })
    }
}
