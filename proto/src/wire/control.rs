use super::{Header, Kind, WireError, open, start};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum Role {
    Replay = 1,
    Learner = 2,
    Actor = 3,
}

impl Role {
    pub fn name(self) -> &'static str {
        match self {
            Self::Replay => "replay",
            Self::Learner => "learner",
            Self::Actor => "actor",
        }
    }
}

/// Sent by a process once it has opened its services: who it is and what it was started for.
/// The protocol version travels in every header; the receiver refuses a sender whose env spec
/// or networks differ from its own ([`Hello::check`]) and drops what it sends. Body: role u8,
/// reserved u8 × 3, pid u32, env spec hash u64 ([`crate::RunSpec::hash`]), network spec hash
/// u64 (of the policy it loads weights into; 0 = says nothing about networks), stream u32 (of
/// its transition batches, so the replay acknowledges it before its first batch is taken).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Hello {
    pub role: Role,
    pub id: u32,
    pub pid: u32,
    pub spec_hash: u64,
    pub net_hash: u64,
    pub stream: u32,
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
        w.u64(self.net_hash);
        w.u32(self.stream);
    }

    /// Refuses a peer started for another env or other networks, naming which differs.
    /// `net_hash` = `None`: this side does not know the networks (the replay).
    pub fn check(&self, spec_hash: u64, net_hash: Option<u64>) -> Result<(), WireError> {
        if self.spec_hash != spec_hash {
            return Err(WireError::OtherSpec {
                what: "env spec",
                expected: spec_hash,
                got: self.spec_hash,
            });
        }
        match net_hash {
            Some(expected) if self.net_hash != 0 && self.net_hash != expected => {
                Err(WireError::OtherSpec {
                    what: "networks",
                    expected,
                    got: self.net_hash,
                })
            }
            _ => Ok(()),
        }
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
        let net_hash = r.u64("net_hash")?;
        let stream = r.u32("stream")?;
        r.finish()?;
        Ok(Self {
            role,
            id: h.sender,
            pid,
            spec_hash,
            net_hash,
            stream,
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
