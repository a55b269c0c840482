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
/// its transition batches, so the replay acknowledges it before its first batch is taken),
/// env spec (u32 length + UTF-8, at most [`MAX_SPEC_JSON`] bytes: the [`crate::RunSpec`] of
/// the env it brings as JSON, for a run whose env is served where its actors are; empty: it
/// asks what the run's is), host (u32 length + UTF-8, at most [`MAX_HOST`] bytes: the machine
/// it runs on, for the run's output).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Hello {
    pub role: Role,
    pub id: u32,
    pub pid: u32,
    pub spec_hash: u64,
    pub net_hash: u64,
    pub stream: u32,
    pub spec_json: String,
    pub host: String,
}

/// The longest env spec a [`Hello`] carries.
pub const MAX_SPEC_JSON: usize = 1 << 20;

/// The longest host name a [`Hello`] or [`ActorEvent`] carries (a DNS name is at most 253).
pub const MAX_HOST: usize = 255;

/// This machine's name (`/etc/hostname`, or `HOSTNAME`), for [`Hello::host`].
pub fn hostname() -> String {
    let name = std::fs::read_to_string("/etc/hostname")
        .ok()
        .or_else(|| std::env::var("HOSTNAME").ok())
        .unwrap_or_default();
    let name = name.trim();
    let mut end = name.len().min(MAX_HOST);
    while !name.is_char_boundary(end) {
        end -= 1;
    }
    name[..end].to_string()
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
        w.text(&self.spec_json);
        w.text(&self.host);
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
        let spec_json = r.text("spec_json", MAX_SPEC_JSON)?;
        let host = r.text("host", MAX_HOST)?;
        r.finish()?;
        Ok(Self {
            role,
            id: h.sender,
            pid,
            spec_hash,
            net_hash,
            host,
            stream,
            spec_json,
        })
    }
}

/// An actor's status, about once a second (also while its envs wait on a full spool), and
/// the lease of its link: a replay that hears none for a few seconds takes the link to be
/// down. Body: env_steps u64, weight_version u64 (what it acts with), sent_us u64 (the
/// actor's own clock; the replay's next [`crate::wire::Ack`] echoes it, which times the
/// round trip), rtt_us u64 (the last round trip, 0 before the first), bytes_in u64 (all the
/// actor received: weights, acks), spooled u32 (batches waiting to be sent), reconnects u32
/// (times its link came back after a silence).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Heartbeat {
    pub actor: u32,
    pub seq: u64,
    pub env_steps: u64,
    pub weight_version: u64,
    pub sent_us: u64,
    pub rtt_us: u64,
    pub bytes_in: u64,
    pub spooled: u32,
    pub reconnects: u32,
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
        w.u64(self.sent_us);
        w.u64(self.rtt_us);
        w.u64(self.bytes_in);
        w.u32(self.spooled);
        w.u32(self.reconnects);
    }

    pub fn decode(bytes: &[u8], run: u64) -> Result<Self, WireError> {
        let (h, mut r) = open(bytes, Kind::Heartbeat, run)?;
        let hb = Self {
            actor: h.sender,
            seq: h.seq,
            env_steps: r.u64("env_steps")?,
            weight_version: r.u64("weight_version")?,
            sent_us: r.u64("sent_us")?,
            rtt_us: r.u64("rtt_us")?,
            bytes_in: r.u64("bytes_in")?,
            spooled: r.u32("spooled")?,
            reconnects: r.u32("reconnects")?,
        };
        r.finish()?;
        Ok(hb)
    }
}

/// What became of an actor, as the replay sees it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ActorChange {
    /// Its hello was accepted (once per process).
    Joined = 1,
    /// Its heartbeats stopped for the replay's lease.
    LinkDown = 2,
    /// Its heartbeats returned.
    LinkBack = 3,
}

/// Replay → watchers (the launcher): an actor joined, or its link went down or came back, so
/// the run's output shows actors of other hosts too. Body: pid u32, change u8, 3 reserved,
/// host (as in [`Hello`]); the header's sender is the actor.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ActorEvent {
    pub actor: u32,
    pub pid: u32,
    pub change: ActorChange,
    pub host: String,
}

impl ActorEvent {
    pub fn encode(&self, run: u64, buf: &mut Vec<u8>) {
        let header = Header {
            kind: Kind::ActorEvent,
            run,
            sender: self.actor,
            seq: 0,
        };
        let mut w = start(buf, &header);
        w.u32(self.pid);
        w.u8(self.change as u8);
        w.bytes(&[0; 3]);
        w.text(&self.host);
    }

    pub fn decode(bytes: &[u8], run: u64) -> Result<Self, WireError> {
        let (h, mut r) = open(bytes, Kind::ActorEvent, run)?;
        let pid = r.u32("pid")?;
        let change = match r.u8("change")? {
            1 => ActorChange::Joined,
            2 => ActorChange::LinkDown,
            3 => ActorChange::LinkBack,
            v => {
                return Err(WireError::Insane {
                    field: "change",
                    value: v as u64,
                });
            }
        };
        r.take(3, "reserved")?;
        let host = r.text("host", MAX_HOST)?;
        r.finish()?;
        Ok(Self {
            actor: h.sender,
            pid,
            change,
            host,
        })
    }
}
