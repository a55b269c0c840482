use super::{Header, Kind, WireError, count, open, start};

/// New priorities for sampled keys, learner → replay. Body: count u32, reserved u32, keys
/// u64 × n, priorities f32 × n (finite, ≥ 0).
#[derive(Clone, Debug, PartialEq)]
pub struct PriorityUpdate {
    pub seq: u64,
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
        w.u64s(&self.keys);
        w.f32s(&self.priorities);
        Ok(())
    }

    pub fn decode(bytes: &[u8], run: u64) -> Result<Self, WireError> {
        let (h, mut r) = open(bytes, Kind::Priorities, run)?;
        let n = count(r.u32("count")?, "count")?;
        r.u32("reserved")?;
        let need = super::HEADER_LEN + 8 + 12 * n;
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
            keys,
            priorities,
        })
    }
}
