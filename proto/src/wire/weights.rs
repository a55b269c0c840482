use super::{EvalOrder, Header, Kind, MAX_WEIGHT_BYTES, WireError, open, start};

/// The learner's current weights. Body: version u64 (the learner's grad step), config hash
/// u64 (of the network config, so an actor never loads weights for other networks), length
/// u64, then that many bytes of a safetensors file (parsed by the receiver), then the
/// evaluation due: u8 0, or 1 and an [`EvalOrder`] (id u64, episodes u32, seed u64).
#[derive(Clone, Debug, PartialEq)]
pub struct WeightSnapshot {
    pub version: u64,
    pub config_hash: u64,
    pub safetensors: Vec<u8>,
    pub eval: Option<EvalOrder>,
}

impl WeightSnapshot {
    pub fn encode(&self, run: u64, buf: &mut Vec<u8>) {
        let header = Header {
            kind: Kind::Weights,
            run,
            sender: 0,
            seq: self.version,
        };
        let mut w = start(buf, &header);
        w.u64(self.version);
        w.u64(self.config_hash);
        w.u64(self.safetensors.len() as u64);
        w.bytes(&self.safetensors);
        EvalOrder::write(self.eval.as_ref(), &mut w);
    }

    /// Decodes a snapshot; with `config_hash`, one for other networks is refused.
    pub fn decode(bytes: &[u8], run: u64, config_hash: Option<u64>) -> Result<Self, WireError> {
        let v = Self::view(bytes, run, config_hash)?;
        Ok(Self {
            version: v.version,
            config_hash: v.config_hash,
            safetensors: v.safetensors.to_vec(),
            eval: v.eval,
        })
    }

    /// [`WeightSnapshot::decode`] in place: the safetensors bytes are borrowed from `bytes`
    /// (a shared-memory sample), so the receiver makes the one copy its loader needs.
    pub fn view(
        bytes: &[u8],
        run: u64,
        config_hash: Option<u64>,
    ) -> Result<WeightView<'_>, WireError> {
        let (_, mut r) = open(bytes, Kind::Weights, run)?;
        let version = r.u64("version")?;
        let hash = r.u64("config_hash")?;
        if let Some(expected) = config_hash.filter(|&e| e != hash) {
            return Err(WireError::OtherSpec {
                what: "networks",
                expected,
                got: hash,
            });
        }
        let len = r.u64("length")?;
        if len as usize > MAX_WEIGHT_BYTES {
            return Err(WireError::Insane {
                field: "length",
                value: len,
            });
        }
        let safetensors = r.take(len as usize, "safetensors")?;
        let eval = EvalOrder::read(&mut r)?;
        r.finish()?;
        Ok(WeightView {
            version,
            config_hash: hash,
            safetensors,
            eval,
        })
    }
}

/// A [`WeightSnapshot`] read in place.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct WeightView<'a> {
    pub version: u64,
    pub config_hash: u64,
    pub safetensors: &'a [u8],
    pub eval: Option<EvalOrder>,
}
