use super::{Header, Kind, WireError, open, start};

/// How a join refusal starts when another live process holds the actor id asked for: asked
/// again, it passes once that process has fallen silent (it died, or moved), and never while it
/// acts. Every other refusal is final.
pub const IN_USE: &str = "actor id in use: ";

/// The largest text a [`RunInfo`] field may hold (1 MiB): a config is a few KiB.
const MAX_TEXT: usize = 1 << 20;

/// The replay's answer to a remote actor's join query: the run as its run directory holds it,
/// so an actor on another host needs no copy of it. Body: u32 length + UTF-8 of `spec.json`,
/// u32 length + UTF-8 of `config.toml`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RunInfo {
    pub spec_json: String,
    pub config_toml: String,
}

impl RunInfo {
    pub fn encode(&self, run: u64, buf: &mut Vec<u8>) {
        let header = Header {
            kind: Kind::RunInfo,
            run,
            sender: 0,
            seq: 0,
        };
        let mut w = start(buf, &header);
        w.text(&self.spec_json);
        w.text(&self.config_toml);
    }

    pub fn decode(bytes: &[u8], run: u64) -> Result<Self, WireError> {
        let (_, mut r) = open(bytes, Kind::RunInfo, run)?;
        let spec_json = r.text("spec_json", MAX_TEXT)?;
        let config_toml = r.text("config_toml", MAX_TEXT)?;
        r.finish()?;
        Ok(Self {
            spec_json,
            config_toml,
        })
    }
}

/// Replay → actors: the run is over; an actor sends what it holds and exits. Header only.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Stop;

impl Stop {
    pub fn encode(&self, run: u64, buf: &mut Vec<u8>) {
        let header = Header {
            kind: Kind::Stop,
            run,
            sender: 0,
            seq: 0,
        };
        start(buf, &header);
    }

    pub fn decode(bytes: &[u8], run: u64) -> Result<Self, WireError> {
        let (_, r) = open(bytes, Kind::Stop, run)?;
        r.finish()?;
        Ok(Self)
    }
}
