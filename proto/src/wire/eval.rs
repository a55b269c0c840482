use super::codec::{Reader, Writer};
use super::{Header, Kind, WireError, open, start};

/// An evaluation the learner asks of an actor (the one the replay names in its acks) while
/// evaluations run where the env is: `episodes` episodes of the greedy policy of these weights,
/// env `i` seeded with `seed + i`. Every snapshot carries the order until its report arrives.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct EvalOrder {
    pub id: u64,
    pub episodes: u32,
    pub seed: u64,
}

/// Most episodes one evaluation may hold.
pub const MAX_EVAL_EPISODES: u32 = 10_000;

impl EvalOrder {
    pub(super) fn write(order: Option<&Self>, w: &mut Writer) {
        w.u8(order.is_some() as u8);
        if let Some(o) = order {
            w.u64(o.id);
            w.u32(o.episodes);
            w.u64(o.seed);
        }
    }

    pub(super) fn read(r: &mut Reader) -> Result<Option<Self>, WireError> {
        if r.flags(1, "eval")?[0] == 0 {
            return Ok(None);
        }
        let id = r.u64("eval id")?;
        let episodes = r.u32("eval episodes")?;
        if episodes == 0 || episodes > MAX_EVAL_EPISODES {
            return Err(WireError::Insane {
                field: "eval episodes",
                value: episodes as u64,
            });
        }
        let seed = r.u64("eval seed")?;
        Ok(Some(Self { id, episodes, seed }))
    }
}

/// Actor → replay → learner: what an [`EvalOrder`] gave. Body: id u64, version u64 (the
/// weights evaluated), count `n` u32 (1..=[`MAX_EVAL_EPISODES`]), returns f64 × `n` (finite),
/// lengths u32 × `n`; the header's sender is the actor.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalReport {
    pub actor: u32,
    pub id: u64,
    pub version: u64,
    pub returns: Vec<f64>,
    pub lengths: Vec<u32>,
}

impl EvalReport {
    pub fn encode(&self, run: u64, buf: &mut Vec<u8>) -> Result<(), WireError> {
        let n = self.returns.len();
        if n != self.lengths.len() {
            return Err(WireError::Mismatch {
                field: "lengths",
                expected: n,
                got: self.lengths.len(),
            });
        }
        let header = Header {
            kind: Kind::EvalReport,
            run,
            sender: self.actor,
            seq: self.id,
        };
        let mut w = start(buf, &header);
        w.u64(self.id);
        w.u64(self.version);
        w.u32(n as u32);
        for r in &self.returns {
            w.f64(*r);
        }
        for l in &self.lengths {
            w.u32(*l);
        }
        Ok(())
    }

    pub fn decode(bytes: &[u8], run: u64) -> Result<Self, WireError> {
        let (h, mut r) = open(bytes, Kind::EvalReport, run)?;
        let id = r.u64("id")?;
        let version = r.u64("version")?;
        let n = r.u32("count")?;
        if n == 0 || n > MAX_EVAL_EPISODES {
            return Err(WireError::Insane {
                field: "count",
                value: n as u64,
            });
        }
        let returns = (0..n)
            .map(|i| match r.f64("returns")? {
                x if x.is_finite() => Ok(x),
                _ => Err(WireError::NotFinite {
                    field: "returns",
                    index: i as usize,
                }),
            })
            .collect::<Result<Vec<_>, _>>()?;
        let lengths = (0..n)
            .map(|_| r.u32("lengths"))
            .collect::<Result<Vec<_>, _>>()?;
        r.finish()?;
        Ok(Self {
            actor: h.sender,
            id,
            version,
            returns,
            lengths,
        })
    }
}
