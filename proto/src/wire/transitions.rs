use super::{Expect, Header, Kind, WireError, check_columns, count, dim, open, start};
use std::borrow::Cow;

/// A batch of transitions from one actor, columnar. Body after the header:
///
/// | field | type |
/// |---|---|
/// | count `n` | u32, 1..=[`MAX_ROWS`](super::MAX_ROWS) |
/// | obs_dim `d`, act_dim `a` | u16, u16 (must match the run) |
/// | flags | u32: bit 0 = priorities present |
/// | obs, action, reward, next_obs | f32 × `n·d`, `n·a`, `n`, `n·d` |
/// | priority | f32 × `n`, only when flagged; finite, ≥ 0 |
/// | terminated, truncated | u8 × `n` each, 0 or 1 |
#[derive(Clone, Debug, PartialEq)]
pub struct TransitionBatch {
    pub actor: u32,
    pub seq: u64,
    pub obs: Vec<f32>,
    pub action: Vec<f32>,
    pub reward: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub terminated: Vec<u8>,
    pub truncated: Vec<u8>,
    pub priority: Option<Vec<f32>>,
}

impl TransitionBatch {
    pub fn len(&self) -> usize {
        self.reward.len()
    }

    pub fn is_empty(&self) -> bool {
        self.reward.is_empty()
    }

    /// Encodes into `buf` (cleared first). The column lengths must agree with `len()` and the
    /// dims; a mismatch is an error, so a sender cannot emit what a receiver would refuse.
    pub fn encode(
        &self,
        run: u64,
        obs_dim: usize,
        act_dim: usize,
        buf: &mut Vec<u8>,
    ) -> Result<(), WireError> {
        let n = self.len();
        let checks = [
            ("obs", n * obs_dim, self.obs.len()),
            ("action", n * act_dim, self.action.len()),
            ("next_obs", n * obs_dim, self.next_obs.len()),
            ("terminated", n, self.terminated.len()),
            ("truncated", n, self.truncated.len()),
            ("priority", n, self.priority.as_ref().map_or(n, Vec::len)),
        ];
        check_columns(&checks)?;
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
        w.f32s(&self.obs);
        w.f32s(&self.action);
        w.f32s(&self.reward);
        w.f32s(&self.next_obs);
        if let Some(p) = &self.priority {
            w.f32s(p);
        }
        w.bytes(&self.terminated);
        w.bytes(&self.truncated);
        Ok(())
    }

    /// Decodes a batch into owned columns.
    pub fn decode(bytes: &[u8], expect: &Expect) -> Result<Self, WireError> {
        Self::view(bytes, expect).map(TransitionView::into_owned)
    }

    /// Validates a batch and reads it in place: columns borrow `bytes` where they are aligned
    /// for f32 (as messages in shared memory are), and are copied only where not. Validation is
    /// the same as [`TransitionBatch::decode`]'s.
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
        // The exact length is known now: refuse before reading (and allocating) anything.
        let need = super::HEADER_LEN + 12 + n * (4 * (2 * d + a + 1 + flags as usize) + 2);
        if bytes.len() != need {
            return Err(WireError::TrailingBytes {
                expected: need,
                got: bytes.len(),
            });
        }
        let obs = r.finite_f32s(n * d, "obs")?;
        let action = r.finite_f32s(n * a, "action")?;
        let reward = r.finite_f32s(n, "reward")?;
        let next_obs = r.finite_f32s(n * d, "next_obs")?;
        let priority = match flags {
            1 => {
                let p = r.finite_f32s(n, "priority")?;
                if let Some(index) = p.iter().position(|&x| x < 0.0) {
                    return Err(WireError::Negative {
                        field: "priority",
                        index,
                    });
                }
                Some(p)
            }
            _ => None,
        };
        let terminated = r.flags(n, "terminated")?;
        let truncated = r.flags(n, "truncated")?;
        r.finish()?;
        Ok(TransitionView {
            actor: h.sender,
            seq: h.seq,
            obs,
            action,
            reward,
            next_obs,
            terminated,
            truncated,
            priority,
        })
    }
}

/// A validated [`TransitionBatch`] read in place; see [`TransitionBatch::view`].
#[derive(Clone, Debug, PartialEq)]
pub struct TransitionView<'a> {
    pub actor: u32,
    pub seq: u64,
    pub obs: Cow<'a, [f32]>,
    pub action: Cow<'a, [f32]>,
    pub reward: Cow<'a, [f32]>,
    pub next_obs: Cow<'a, [f32]>,
    pub terminated: &'a [u8],
    pub truncated: &'a [u8],
    pub priority: Option<Cow<'a, [f32]>>,
}

impl TransitionView<'_> {
    pub fn len(&self) -> usize {
        self.reward.len()
    }

    pub fn is_empty(&self) -> bool {
        self.reward.is_empty()
    }

    pub fn into_owned(self) -> TransitionBatch {
        TransitionBatch {
            actor: self.actor,
            seq: self.seq,
            obs: self.obs.into_owned(),
            action: self.action.into_owned(),
            reward: self.reward.into_owned(),
            next_obs: self.next_obs.into_owned(),
            terminated: self.terminated.to_vec(),
            truncated: self.truncated.to_vec(),
            priority: self.priority.map(Cow::into_owned),
        }
    }
}
