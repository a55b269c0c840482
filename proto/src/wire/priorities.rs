use super::{Header, Kind, WireError, count, open, start};

/// New priorities for sampled keys, learner → replay. Body: count u32, reserved u32,
/// grad_step u64 (the learner's updates so far: the replay reports each actor's weight lag
/// against it), keys u64 × n, priorities f32 × n (finite, ≥ 0).
#[derive(Clone, Debug, PartialEq)]
pub struct PriorityUpdate {
    pub seq: u64,
    pub grad_step: u64,
    pub keys: Vec<u64>,
    pub priorities: Vec<f32>,
}

impl PriorityUpdate {
    pub fn encode(&self, run: u64, buf: &mut Vec<u8>) -> Result<(), WireError> {
        if self.keys.len() != self.priorities.len() {
            return Err(WireError::Mismatch {
                field: "priorities",
                expected: self.keys.len(),
                got: self.priorities.len(),
            });
        }
        let header = Header {
            kind: Kind::Priorities,
            run,
            sender: 0,
            seq: self.seq,
        };
        let mut w = start(buf, &header);
        w.u32(self.keys.len() as u32);
        w.u32(0);
        w.u64(self.grad_step);
        w.u64s(&self.keys);
        w.f32s(&self.priorities);
        Ok(())
    }

    pub fn decode(bytes: &[u8], run: u64) -> Result<Self, WireError> {
        let (h, mut r) = open(bytes, Kind::Priorities, run)?;
        let n = count(r.u32("count")?, "count")?;
        r.u32("reserved")?;
        let grad_step = r.u64("grad_step")?;
        let need = super::HEADER_LEN + 16 + 12 * n;
        if bytes.len() != need {
            return Err(WireError::TrailingBytes {
                expected: need,
                got: bytes.len(),
            });
        }
        let keys = r.u64s(n, "keys")?;
        let priorities = r.finite_f32s(n, "priorities")?.into_owned();
        if let Some(index) = priorities.iter().position(|&p| p < 0.0) {
            return Err(WireError::Negative {
                field: "priorities",
                index,
            });
        }
        r.finish()?;
        Ok(Self {
            seq: h.seq,
            grad_step,
            keys,
            priorities,
        })
    }
}
