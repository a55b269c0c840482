//! The replay server's data on disk: every batch it takes is appended to MCAP segment files as
//! it arrives, by a thread of its own, so a replay killed at any moment (`kill -9`, the OOM
//! killer, a power cut) comes back with all of it but the last flush interval and what still
//! waited for the disk (at most [`PersistConfig::queue_s`] and `queue_bytes` of batches), and
//! inserting or sampling never waits for the disk.
//!
//! # Layout
//!
//! `<run-dir>/replay/`:
//!
//! | file | holds |
//! |---|---|
//! | `segment-<key>.mcap` | the batches taken from replay key `<key>` (20 digits) on, [`PersistConfig::segment_rows`] rows at most |
//! | `priorities.safetensors` | the priorities of the rows held, rewritten whole every [`PersistConfig::priorities_every_s`] |
//!
//! A segment is an MCAP file (profile `apex-replay`): zstd-compressed chunks with CRCs, flushed
//! (chunk closed, `fsync`) every [`PersistConfig::flush_every_s`], message indexes, and a
//! summary once the segment is closed. The segment open when a replay was killed has no summary:
//! its closed chunks are read back, the one being written is not (a count says how many bytes).
//! A segment is removed once FIFO eviction has passed its last row.
//!
//! One channel, topic `transitions`, message encoding `apex-transitions/1`, schema
//! `apex.TransitionBatch` (encoding `apex-layout/1`: [`LAYOUT`], the table below as text);
//! channel metadata `obs_dim`, `act_dim`, `env`, `spec_hash` (hex). One message is one actor
//! batch as the replay took it, `log_time` when (ns since the Unix epoch). Its data,
//! little-endian:
//!
//! | offset | field | type |
//! |---|---|---|
//! | 0 | `first_key`: the replay key of row 0 (keys number every transition taken) | u64 |
//! | 8 | `seq`: the batch's number in its actor's stream | u64 |
//! | 16 | `actor` | u32 |
//! | 20 | `stream`: the actor process's stream id (new at each start) | u32 |
//! | 24 | `n`: rows | u32 |
//! | 28 | `flags`: bit 0 = initial priorities present | u32 |
//! | 32 | `obs`, `action`, `reward`, `next_obs`, then `priority` if flagged | f32 × n·obs_dim, n·act_dim, n, n·obs_dim, n |
//! | … | `terminated`, `truncated` | u8 × n each, 0 or 1 |
//!
//! `priorities.safetensors` (an [`apex_proto::tensor_file`], `format = "apex-replay-priorities"`,
//! `version = "1"`): tensor `scaled` `[m]`, the `p^α` of keys `first_key..first_key + m`, and
//! metadata `first_key`, `max_priority`, `sampled_batches` (β's clock), `alpha`. Rows newer than
//! it get their initial priority back, or the largest. The rate limiter is not restored: a
//! recovered replay counts what it holds as warm-up, and the replay ratio starts again at the
//! learner's next update batch.
//!
//! # Recovery
//!
//! [`recover`] reads every segment in key order and restores the rows of the newest `capacity`
//! keys under their own keys, so the priorities file and the learner's updates still find
//! them. A key no segment holds (a write that failed or was refused while the disk was
//! behind, a damaged chunk) comes back as an empty slot: never sampled, counted; keys older
//! than the oldest row left (the oldest segment deleted or unreadable) are counted, not held. Anything a file
//! holds is checked as untrusted input: a damaged or truncated chunk ends that segment there
//! (counted, with the reason); a segment of another env spec is an error.

use crate::ReplayError;
use apex_proto::TransitionBuf;
use apex_proto::wire::{TransitionBatch, TransitionView};
use mcap::{Compression, WriteOptions};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// The run directory's folder of segments.
pub const DIR: &str = "replay";
const PRIORITIES: &str = "priorities.safetensors";
const PRIORITIES_FORMAT: &str = "apex-replay-priorities";
const VERSION: &str = "1";
const TOPIC: &str = "transitions";
const ENCODING: &str = "apex-transitions/1";
const SCHEMA: &str = "apex.TransitionBatch";
const SCHEMA_ENCODING: &str = "apex-layout/1";
/// Bytes before the columns.
const HEAD: usize = 32;
/// A segment whose write failed is followed by a new one no sooner than this.
const RETRY_AFTER: Duration = Duration::from_secs(5);

/// The message layout, as the schema record carries it.
pub const LAYOUT: &str = "little-endian; u64 first_key, u64 seq, u32 actor, u32 stream, u32 n, \
u32 flags (bit 0: priority present); f32 obs[n][obs_dim], f32 action[n][act_dim], f32 reward[n], \
f32 next_obs[n][obs_dim], f32 priority[n] if flagged; u8 terminated[n], u8 truncated[n]";

/// `[persistence]` of `config.toml`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PersistConfig {
    /// Append every transition taken to segments in `<run-dir>/replay/` (off: the replay
    /// starts empty after any restart).
    pub enabled: bool,
    /// Seconds between flushes (chunk closed and `fsync`ed): what a crash loses of a disk that
    /// keeps up.
    pub flush_every_s: f64,
    /// Rows per segment file.
    pub segment_rows: u64,
    /// Seconds between rewrites of the priorities file.
    pub priorities_every_s: f64,
    /// Bytes of batches waiting for the disk at most; beyond, batches are kept in memory only
    /// (counted as not persisted) until the disk catches up.
    pub queue_bytes: u64,
    /// Seconds a batch may wait for the disk at most, the same way: with `flush_every_s`, what
    /// a kill -9 loses at worst (whichever of this and `queue_bytes` comes first).
    pub queue_s: f64,
    /// How chunks are compressed.
    pub compression: Codec,
}

/// A segment chunk's compression.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Codec {
    /// zstd at level 1.
    #[default]
    Zstd,
    /// LZ4: faster, larger.
    Lz4,
    None,
}

impl Codec {
    fn options(self, o: WriteOptions) -> WriteOptions {
        match self {
            // On the writer thread itself: zstd's workers would copy every chunk once more and
            // take cores from the actors for no gain at 4 MiB chunks.
            Codec::Zstd => o
                .compression(Some(Compression::Zstd))
                .compression_level(1)
                .compression_threads(0),
            Codec::Lz4 => o.compression(Some(Compression::Lz4)),
            Codec::None => o.compression(None),
        }
    }
}

impl Default for PersistConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            flush_every_s: 1.0,
            segment_rows: 100_000,
            priorities_every_s: 10.0,
            queue_bytes: 256 << 20,
            queue_s: 2.0,
            compression: Codec::default(),
        }
    }
}

impl PersistConfig {
    pub fn validate(&self) -> Result<(), ReplayError> {
        let bad = |key, reason: &str| {
            Err(ReplayError::BadConfig {
                key,
                reason: reason.to_string(),
            })
        };
        let seconds = |x: f64| x.is_finite() && x > 0.0 && x <= 3600.0;
        if !seconds(self.flush_every_s) {
            return bad("persistence.flush_every_s", "must lie in (0, 3600]");
        }
        if !seconds(self.priorities_every_s) {
            return bad("persistence.priorities_every_s", "must lie in (0, 3600]");
        }
        if self.segment_rows == 0 {
            return bad("persistence.segment_rows", "must be positive");
        }
        if self.queue_bytes < 1 << 20 {
            return bad("persistence.queue_bytes", "must be at least 1 MiB");
        }
        if !seconds(self.queue_s) {
            return bad("persistence.queue_s", "must lie in (0, 3600]");
        }
        Ok(())
    }
}

#[derive(Debug, thiserror::Error)]
pub enum SegmentError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: written for {what}; this run has {expected} (another run's data?)")]
    OtherRun {
        path: String,
        what: String,
        expected: String,
    },
    #[error(
        "{path}: changed while the replay was recovered from it (its record of key {key} is gone); is another replay writing to this run directory?"
    )]
    Changed { path: String, key: u64 },
    #[error(transparent)]
    Replay(#[from] ReplayError),
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> SegmentError + '_ {
    move |source| SegmentError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// What the segments describe the data as: checked at recovery against the run.
#[derive(Clone, Debug, PartialEq)]
pub struct SegmentMeta {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub env: String,
    pub spec_hash: u64,
}

impl SegmentMeta {
    fn channel(&self) -> BTreeMap<String, String> {
        BTreeMap::from([
            ("obs_dim".into(), self.obs_dim.to_string()),
            ("act_dim".into(), self.act_dim.to_string()),
            ("env".into(), self.env.clone()),
            ("spec_hash".into(), format!("{:016x}", self.spec_hash)),
        ])
    }
}

/// One batch as a segment message holds it (see the module's table): an actor's batch and the
/// replay key of its first row.
#[derive(Clone, Debug, PartialEq)]
pub struct Record<'a> {
    pub first_key: u64,
    pub batch: TransitionBatch<'a>,
}

impl Record<'_> {
    pub fn len(&self) -> usize {
        self.batch.rows.len()
    }

    pub fn is_empty(&self) -> bool {
        self.batch.rows.is_empty()
    }

    pub fn encode(&self, out: &mut Vec<u8>) {
        let (b, r) = (&self.batch, &self.batch.rows);
        out.clear();
        out.extend_from_slice(&self.first_key.to_le_bytes());
        out.extend_from_slice(&b.seq.to_le_bytes());
        out.extend_from_slice(&b.actor.to_le_bytes());
        out.extend_from_slice(&b.stream.to_le_bytes());
        out.extend_from_slice(&(r.len() as u32).to_le_bytes());
        out.extend_from_slice(&(b.priority.is_some() as u32).to_le_bytes());
        let floats = [
            r.obs,
            r.action,
            r.reward,
            r.next_obs,
            b.priority.unwrap_or(&[]),
        ];
        for col in floats {
            out.extend_from_slice(bytemuck::cast_slice(col));
        }
        out.extend_from_slice(r.terminated);
        out.extend_from_slice(r.truncated);
    }
}

/// A decoded record that owns its columns.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct OwnedRecord {
    pub first_key: u64,
    pub seq: u64,
    pub actor: u32,
    pub stream: u32,
    rows: TransitionBuf,
    priority: Option<Vec<f32>>,
}

impl OwnedRecord {
    pub fn record(&self) -> Record<'_> {
        Record {
            first_key: self.first_key,
            batch: TransitionBatch {
                actor: self.actor,
                stream: self.stream,
                seq: self.seq,
                rows: self.rows.rows(),
                priority: self.priority.as_deref(),
            },
        }
    }

    /// Validates a message's data for the dims, as input from a file: exact length, finite
    /// floats, non-negative priorities, 0/1 flags. The reason names the field.
    pub fn decode(data: &[u8], obs_dim: usize, act_dim: usize) -> Result<Self, String> {
        let u32_at =
            |o: usize| u32::from_le_bytes([data[o], data[o + 1], data[o + 2], data[o + 3]]);
        let u64_at = |o: usize| (u32_at(o) as u64) | ((u32_at(o + 4) as u64) << 32);
        if data.len() < HEAD {
            return Err(format!(
                "{} bytes, shorter than the {HEAD}-byte head",
                data.len()
            ));
        }
        let (n, flags) = (u32_at(24) as usize, u32_at(28));
        if flags > 1 {
            return Err(format!("flags {flags}: only bit 0 is defined"));
        }
        let body = TransitionView::columns(
            &data[HEAD..],
            (n, obs_dim, act_dim),
            flags == 1,
            (u32_at(16), u32_at(20), u64_at(8)),
        )
        .map_err(|e| e.to_string())?;
        let b = body.batch();
        keys_in_range(u64_at(0), n)?;
        let mut rows = TransitionBuf::default();
        rows.extend(&b.rows);
        Ok(Self {
            first_key: u64_at(0),
            seq: b.seq,
            actor: b.actor,
            stream: b.stream,
            rows,
            priority: b.priority.map(<[f32]>::to_vec),
        })
    }

    fn len(&self) -> usize {
        self.rows.len()
    }
}

/// Past the last key a replay numbers (2^60 transitions: 36,000 years at a million a second):
/// a key read back beyond it is damage, never arithmetic that overflows or a gap of 2^64 rows.
pub const MAX_KEY: u64 = 1 << 60;

/// Keys `first..first + n` must lie below [`MAX_KEY`].
fn keys_in_range(first: u64, n: usize) -> Result<(), String> {
    match first.checked_add(n as u64) {
        Some(end) if end <= MAX_KEY => Ok(()),
        _ => Err(format!(
            "first_key {first} + {n} rows is past {MAX_KEY}, the last key a replay numbers"
        )),
    }
}

fn segment_name(first_key: u64) -> String {
    format!("segment-{first_key:020}.mcap")
}

/// The segments in `dir`, by first key.
pub fn list(dir: &Path) -> Result<Vec<(u64, PathBuf)>, SegmentError> {
    let mut found = Vec::new();
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(found),
        Err(e) => return Err(io(dir)(e)),
    };
    for entry in entries {
        let path = entry.map_err(io(dir))?.path();
        let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
        let key = name
            .strip_prefix("segment-")
            .and_then(|k| k.strip_suffix(".mcap"))
            .and_then(|k| k.parse::<u64>().ok());
        match key {
            Some(key) if key < MAX_KEY => found.push((key, path)),
            Some(key) => {
                tracing::warn!(path = %path.display(), key, "not a segment of this replay: its key is past the last a replay numbers")
            }
            None => {}
        }
    }
    found.sort();
    Ok(found)
}

/// Whether `dir` holds any segment.
pub fn exists(dir: &Path) -> bool {
    list(dir).is_ok_and(|l| !l.is_empty())
}

mod recover;
mod writer;

pub use recover::{Recovered, RecoveryReport, SegmentRead, read, recover};
pub use writer::{Persist, PersistStats};
#[cfg(test)]
use {
    recover::{read_segment, whole_records_end},
    writer::write_priorities,
};

#[cfg(test)]
mod tests;
