//! Little-endian field writer and a bounds-checked reader: the only place that touches bytes.

use super::WireError;
use std::borrow::Cow;

pub(crate) struct Writer<'a> {
    pub(crate) buf: &'a mut Vec<u8>,
}

impl Writer<'_> {
    pub(crate) fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }
    pub(crate) fn u16(&mut self, v: u16) {
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub(crate) fn u32(&mut self, v: u32) {
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub(crate) fn u64(&mut self, v: u64) {
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub(crate) fn f64(&mut self, v: f64) {
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub(crate) fn f32s(&mut self, v: &[f32]) {
        self.buf.reserve(v.len() * 4);
        for x in v {
            self.buf.extend_from_slice(&x.to_le_bytes());
        }
    }
    pub(crate) fn u64s(&mut self, v: &[u64]) {
        for x in v {
            self.buf.extend_from_slice(&x.to_le_bytes());
        }
    }
    pub(crate) fn bytes(&mut self, v: &[u8]) {
        self.buf.extend_from_slice(v);
    }
    /// u32 length + UTF-8.
    pub(crate) fn text(&mut self, v: &str) {
        self.u32(v.len() as u32);
        self.bytes(v.as_bytes());
    }
}

pub(crate) struct Reader<'a> {
    bytes: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    pub(crate) fn new(bytes: &'a [u8], pos: usize) -> Self {
        Self { bytes, pos }
    }

    pub(crate) fn take(&mut self, n: usize, field: &'static str) -> Result<&'a [u8], WireError> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.bytes.len());
        let end = end.ok_or(WireError::Truncated {
            field,
            need: self.pos.saturating_add(n),
            have: self.bytes.len(),
        })?;
        let s = &self.bytes[self.pos..end];
        self.pos = end;
        Ok(s)
    }

    fn array<const N: usize>(&mut self, field: &'static str) -> Result<[u8; N], WireError> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N, field)?);
        Ok(a)
    }

    /// The start of every message of a protocol: its `magic`, then its `version` (u16),
    /// then the kind byte (returned) and a reserved byte.
    pub(crate) fn preamble(&mut self, magic: [u8; 4], version: u16) -> Result<u8, WireError> {
        let got = self.array::<4>("magic")?;
        if got != magic {
            return Err(WireError::BadMagic(got));
        }
        let v = self.u16("version")?;
        if v != version {
            return Err(WireError::Version {
                got: v,
                speaks: version,
            });
        }
        let kind = self.u8("kind")?;
        self.u8("reserved")?;
        Ok(kind)
    }

    /// A [`Writer::text`] of at most `max` bytes.
    pub(crate) fn text(&mut self, field: &'static str, max: usize) -> Result<String, WireError> {
        let n = self.u32(field)? as usize;
        if n > max {
            return Err(WireError::Insane {
                field,
                value: n as u64,
            });
        }
        String::from_utf8(self.take(n, field)?.to_vec()).map_err(|_| WireError::NotText { field })
    }

    pub(crate) fn u8(&mut self, field: &'static str) -> Result<u8, WireError> {
        Ok(self.take(1, field)?[0])
    }
    pub(crate) fn u16(&mut self, field: &'static str) -> Result<u16, WireError> {
        Ok(u16::from_le_bytes(self.array(field)?))
    }
    pub(crate) fn u32(&mut self, field: &'static str) -> Result<u32, WireError> {
        Ok(u32::from_le_bytes(self.array(field)?))
    }
    pub(crate) fn u64(&mut self, field: &'static str) -> Result<u64, WireError> {
        Ok(u64::from_le_bytes(self.array(field)?))
    }
    pub(crate) fn f64(&mut self, field: &'static str) -> Result<f64, WireError> {
        Ok(f64::from_le_bytes(self.array(field)?))
    }

    /// `n` f32s that must all be finite: borrowed from the message where it is aligned for
    /// f32 on a little-endian machine, else copied.
    pub(crate) fn finite_f32s(
        &mut self,
        n: usize,
        field: &'static str,
    ) -> Result<Cow<'a, [f32]>, WireError> {
        let len = n.checked_mul(4).ok_or(WireError::Insane {
            field,
            value: n as u64,
        })?;
        let raw = self.take(len, field)?;
        let v: Cow<'a, [f32]> = match bytemuck::try_cast_slice::<u8, f32>(raw) {
            Ok(v) if cfg!(target_endian = "little") => Cow::Borrowed(v),
            _ => Cow::Owned(
                raw.chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                    .collect(),
            ),
        };
        if all_finite(&v) {
            return Ok(v);
        }
        let index = v.iter().position(|x| !x.is_finite()).unwrap_or_default();
        Err(WireError::NotFinite { field, index })
    }

    pub(crate) fn u64s(&mut self, n: usize, field: &'static str) -> Result<Vec<u64>, WireError> {
        let len = n.checked_mul(8).ok_or(WireError::Insane {
            field,
            value: n as u64,
        })?;
        Ok(self
            .take(len, field)?
            .chunks_exact(8)
            .map(|c| u64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
            .collect())
    }

    /// `n` flags that must each be 0 or 1.
    pub(crate) fn flags(&mut self, n: usize, field: &'static str) -> Result<&'a [u8], WireError> {
        let raw = self.take(n, field)?;
        match raw.iter().position(|&b| b > 1) {
            Some(index) => Err(WireError::BadFlag {
                field,
                index,
                value: raw[index],
            }),
            None => Ok(raw),
        }
    }

    /// Every byte must have been read: a longer message is as wrong as a shorter one.
    pub(crate) fn finish(self) -> Result<(), WireError> {
        if self.pos == self.bytes.len() {
            Ok(())
        } else {
            Err(WireError::TrailingBytes {
                expected: self.pos,
                got: self.bytes.len(),
            })
        }
    }
}

/// Whether every value is finite (its exponent bits are not all set), as a branch-free
/// reduction the compiler vectorizes: the replay checks every float of every batch it takes.
fn all_finite(v: &[f32]) -> bool {
    v.chunks(4096)
        .all(|c| c.iter().fold(0, |m, x| m.max(x.to_bits() & 0x7fff_ffff)) < 0x7f80_0000)
}
