use super::{Expect, Header, Kind, WireError, check_columns, count, dim, open, start};
use crate::{Batch, Draw, PrioritizedBatch};

/// Learner → replay: "send me `batches` minibatches of `batch_size`, for `draw`". Body:
/// batch_size u32, batches u32, draw u8 (0 pre-training, 1 update).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SampleRequest {
    pub seq: u64,
    pub batch_size: u32,
    pub batches: u32,
    pub draw: Draw,
}

/// Most minibatches one request may ask for.
pub const MAX_BATCHES: u32 = 64;

impl SampleRequest {
    pub fn encode(&self, run: u64, buf: &mut Vec<u8>) {
        let header = Header {
            kind: Kind::SampleRequest,
            run,
            sender: 0,
            seq: self.seq,
        };
        let mut w = start(buf, &header);
        w.u32(self.batch_size);
        w.u32(self.batches);
        w.u8(match self.draw {
            Draw::Pretrain => 0,
            Draw::Update => 1,
        });
    }

    pub fn decode(bytes: &[u8], run: u64) -> Result<Self, WireError> {
        let (h, mut r) = open(bytes, Kind::SampleRequest, run)?;
        let batch_size = count(r.u32("batch_size")?, "batch_size")? as u32;
        let batches = r.u32("batches")?;
        if batches == 0 || batches > MAX_BATCHES {
            return Err(WireError::Insane {
                field: "batches",
                value: batches as u64,
            });
        }
        let draw = match r.u8("draw")? {
            0 => Draw::Pretrain,
            1 => Draw::Update,
            other => {
                return Err(WireError::Insane {
                    field: "draw",
                    value: other as u64,
                });
            }
        };
        r.finish()?;
        Ok(Self {
            seq: h.seq,
            batch_size,
            batches,
            draw,
        })
    }
}

/// Replay → learner: one prioritized minibatch. Body: count u32, obs_dim u16, act_dim u16,
/// beta f64, keys u64 × n, weights f32 × n, obs f32 × n·d, action f32 × n·a, reward f32 × n,
/// next_obs f32 × n·d, done u8 × n (0 or 1; 1.0/0.0 once decoded). `seq` is the request's.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SampleReply {
    pub seq: u64,
    pub sample: PrioritizedBatch,
}

impl SampleReply {
    pub fn len(&self) -> usize {
        self.sample.keys.len()
    }

    pub fn is_empty(&self) -> bool {
        self.sample.keys.is_empty()
    }

    pub fn encode(
        &self,
        run: u64,
        obs_dim: usize,
        act_dim: usize,
        buf: &mut Vec<u8>,
    ) -> Result<(), WireError> {
        SampleReplyRef {
            seq: self.seq,
            sample: &self.sample,
        }
        .encode(run, obs_dim, act_dim, buf)
    }

    pub fn decode(bytes: &[u8], expect: &Expect) -> Result<Self, WireError> {
        let (h, mut r) = open(bytes, Kind::SampleReply, expect.run)?;
        let n = count(r.u32("count")?, "count")?;
        let d = dim(r.u16("obs_dim")?, expect.obs_dim, "obs_dim")?;
        let a = dim(r.u16("act_dim")?, expect.act_dim, "act_dim")?;
        let beta = r.f64("beta")?;
        let need = super::HEADER_LEN + 16 + n * (8 + 4 * (2 * d + a + 2) + 1);
        if bytes.len() != need {
            return Err(WireError::TrailingBytes {
                expected: need,
                got: bytes.len(),
            });
        }
        let keys = r.u64s(n, "keys")?;
        let weights = r.finite_f32s(n, "weights")?.into_owned();
        let batch = Batch {
            n,
            obs: r.finite_f32s(n * d, "obs")?.into_owned(),
            action: r.finite_f32s(n * a, "action")?.into_owned(),
            reward: r.finite_f32s(n, "reward")?.into_owned(),
            next_obs: r.finite_f32s(n * d, "next_obs")?.into_owned(),
            done: r.flags(n, "done")?.iter().map(|&x| f32::from(x)).collect(),
        };
        r.finish()?;
        Ok(Self {
            seq: h.seq,
            sample: PrioritizedBatch {
                batch,
                keys,
                weights,
                beta,
            },
        })
    }
}

/// A [`SampleReply`] over a borrowed sample: the replay encodes its sample straight from its
/// own buffers, without first copying them into an owned reply.
#[derive(Clone, Copy, Debug)]
pub struct SampleReplyRef<'a> {
    pub seq: u64,
    pub sample: &'a PrioritizedBatch,
}

impl SampleReplyRef<'_> {
    pub fn encode(
        &self,
        run: u64,
        obs_dim: usize,
        act_dim: usize,
        buf: &mut Vec<u8>,
    ) -> Result<(), WireError> {
        let s = self.sample;
        let b = &s.batch;
        let n = s.keys.len();
        let checks = [
            ("weights", n, s.weights.len()),
            ("n", n, b.n),
            ("obs", n * obs_dim, b.obs.len()),
            ("action", n * act_dim, b.action.len()),
            ("reward", n, b.reward.len()),
            ("next_obs", n * obs_dim, b.next_obs.len()),
            ("done", n, b.done.len()),
        ];
        check_columns(&checks)?;
        let header = Header {
            kind: Kind::SampleReply,
            run,
            sender: 0,
            seq: self.seq,
        };
        let mut w = start(buf, &header);
        w.u32(n as u32);
        w.u16(obs_dim as u16);
        w.u16(act_dim as u16);
        w.f64(s.beta);
        w.u64s(&s.keys);
        w.f32s(&s.weights);
        w.f32s(&b.obs);
        w.f32s(&b.action);
        w.f32s(&b.reward);
        w.f32s(&b.next_obs);
        for &d in &b.done {
            w.u8((d != 0.0) as u8);
        }
        Ok(())
    }
}
