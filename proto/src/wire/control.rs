use super::{Header, Kind, WireError, open, start};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum Role {
    Replay = 1,
    Learner = 2,
    Actor = 3,
}

/// Sent by a process once it has opened its services, and answered by its peer: each side
/// knows the other is connected before it sends anything that must not be lost. Body: role
/// u8, reserved u8 × 3, pid u32, spec hash u64 (of the run spec: both sides must agree).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Hello {
    pub role: Role,
    pub id: u32,
    pub pid: u32,
    pub spec_hash: u64,
}

impl Hello {
    pub fn encode(&self, run: u64, buf: &mut Vec<u8>) {
        let header = Header {
            kind: Kind::Hello,
            run,
            sender: self.id,
            seq: 0,
        };
        let mut w = start(buf, &header);
        w.u8(self.role as u8);
        w.bytes(&[0; 3]);
        w.u32(self.pid);
        w.u64(self.spec_hash);
    }

    pub fn decode(bytes: &[u8], run: u64) -> Result<Self, WireError> {
        let (h, mut r) = open(bytes, Kind::Hello, run)?;
        let role = match r.u8("role")? {
            1 => Role::Replay,
            2 => Role::Learner,
            3 => Role::Actor,
            v => {
                return Err(WireError::Insane {
                    field: "role",
                    value: v as u64,
                });
            }
        };
        r.take(3, "reserved")?;
        let pid = r.u32("pid")?;
        let spec_hash = r.u64("spec_hash")?;
        r.finish()?;
        Ok(Self {
            role,
            id: h.sender,
            pid,
            spec_hash,
        })
    }
}

/// An actor's periodic status. Body: env_steps u64, weight_version u64 (what it acts with).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Heartbeat {
    pub actor: u32,
    pub seq: u64,
    pub env_steps: u64,
    pub weight_version: u64,
}

impl Heartbeat {
    pub fn encode(&self, run: u64, buf: &mut Vec<u8>) {
        let header = Header {
            kind: Kind::Heartbeat,
            run,
            sender: self.actor,
            seq: self.seq,
        };
        let mut w = start(buf, &header);
        w.u64(self.env_steps);
        w.u64(self.weight_version);
    }

    pub fn decode(bytes: &[u8], run: u64) -> Result<Self, WireError> {
        let (h, mut r) = open(bytes, Kind::Heartbeat, run)?;
        let env_steps = r.u64("env_steps")?;
        let weight_version = r.u64("weight_version")?;
        r.finish()?;
        Ok(Self {
            actor: h.sender,
            seq: h.seq,
            env_steps,
            weight_version,
        })
    }
}
