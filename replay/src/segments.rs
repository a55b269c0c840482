//! The replay server's data on disk: every batch it takes is appended to MCAP segment files as
//! it arrives, by a thread of its own, so a replay killed at any moment (`kill -9`, the OOM
//! killer, a power cut) comes back with all of it but the last flush interval, and inserting
//! or sampling never waits for the disk.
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

use crate::{PrioritizedConfig, PrioritizedReplay, PriorityState, ReplayError};
use apex_proto::TransitionBuf;
use apex_proto::tensor_file::{self, FileError};
use apex_proto::wire::{TransitionBatch, TransitionView};
use apex_telemetry::{Counter, Gauge, Metrics};
use mcap::records::MessageHeader;
use mcap::{Compression, WriteOptions};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, VecDeque};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant, SystemTime};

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
    /// Seconds between flushes (chunk closed and `fsync`ed): what a crash may lose at most.
    pub flush_every_s: f64,
    /// Rows per segment file.
    pub segment_rows: u64,
    /// Seconds between rewrites of the priorities file.
    pub priorities_every_s: f64,
    /// Bytes of batches waiting for the disk at most; beyond, batches are kept in memory only
    /// (counted as not persisted) until the disk catches up.
    pub queue_bytes: u64,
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

/// What [`recover`] found, in numbers (written to `replay-stats.json`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RecoveryReport {
    pub segments: u64,
    /// Rows read from the segments, and those restored into the replay (those of the newest
    /// `capacity` keys).
    pub rows_read: u64,
    pub rows_restored: u64,
    /// Keys among those restored that no segment holds a row for (a write that failed or was
    /// refused while the disk was behind, a damaged chunk): held as empty slots, never sampled.
    pub keys_missing: u64,
    /// Keys of the newest `capacity` that are older than the oldest row left (the oldest
    /// segments deleted, or unreadable from their start): lost, and not held as slots.
    pub keys_before_oldest: u64,
    /// Rows read but not restored because a later record's keys went back over them (not
    /// written by a replay: segments from two runs mixed by hand).
    pub rows_overlapped: u64,
    /// Bytes past the last whole record of segments that could not be read to their end (the
    /// chunk a crash cut off, damage), and why, one line per such segment: a replay killed
    /// while writing leaves one, its newest.
    pub unreadable_bytes: u64,
    pub damaged: Vec<String>,
    /// Rows whose priority came from the priorities file (the others got their initial one
    /// or the largest).
    pub priorities_restored: u64,
}

/// A replay rebuilt from its segments.
pub struct Recovered {
    pub replay: PrioritizedReplay,
    /// Each actor's newest batch: (actor, stream, seq).
    pub streams: Vec<(u32, u32, u64)>,
    pub report: RecoveryReport,
    /// The segments as the writer goes on with them: (rows, end key, path).
    segments: Vec<(u64, u64, PathBuf)>,
}

/// Rebuilds the replay of `cfg` from the segments in `dir` (see the module docs); `None` when
/// there are none.
pub fn recover(
    dir: &Path,
    cfg: &PrioritizedConfig,
    meta: &SegmentMeta,
) -> Result<Option<Recovered>, SegmentError> {
    let files = list(dir)?;
    if files.is_empty() {
        return Ok(None);
    }
    let mut report = RecoveryReport::default();
    let mut chain: Vec<OwnedRecord> = Vec::new();
    let mut newest: BTreeMap<u32, (u64, u32, u64)> = BTreeMap::new();
    let mut segments = Vec::new();
    for (first, path) in &files {
        let (records, damage) = read(path, meta)?;
        report.segments += 1;
        let mut end = *first;
        for r in records {
            report.rows_read += r.len() as u64;
            let ordered = chain
                .last()
                .is_none_or(|p| p.first_key + p.len() as u64 <= r.first_key);
            if !ordered {
                report.rows_overlapped += chain.iter().map(|c| c.len() as u64).sum::<u64>();
                chain.clear();
            }
            let at = newest.entry(r.actor).or_default();
            if r.first_key >= at.0 {
                *at = (r.first_key, r.stream, r.seq);
            }
            end = r.first_key + r.len() as u64;
            chain.push(r);
        }
        if let Some((bytes, why)) = damage {
            report.unreadable_bytes += bytes;
            report.damaged.push(format!("{}: {why}", path.display()));
        }
        segments.push((end.saturating_sub(*first), end, path.clone()));
    }
    let state = match read_priorities(&dir.join(PRIORITIES), cfg) {
        Ok(s) => s,
        Err(e) => {
            report.damaged.push(e.to_string());
            None
        }
    };
    let end = chain.last().map_or(0, |r| r.first_key + r.len() as u64);
    let start = chain.first().map_or(0, |r| r.first_key);
    let window = end.saturating_sub(cfg.capacity as u64);
    let keep_from = start.max(window);
    report.keys_before_oldest = start.saturating_sub(window);
    let obs_dim = meta.obs_dim;
    let mut replay = PrioritizedReplay::resumed(
        cfg.clone(),
        obs_dim,
        meta.act_dim,
        keep_from,
        state.as_ref(),
    )?;
    let kept = state
        .as_ref()
        .map_or(0..0, |s| s.first_key..s.first_key + s.scaled.len() as u64);
    for r in chain
        .iter()
        .filter(|r| r.first_key + r.len() as u64 > keep_from)
    {
        // Only the rows from `keep_from` on, of the record that straddles it.
        let (rec, from) = (r.record(), keep_from.saturating_sub(r.first_key) as usize);
        let at = r.first_key + from as u64;
        if at > replay.inserted() {
            report.keys_missing += at - replay.inserted();
            replay.restore_gap(at - replay.inserted());
        }
        let rows = rec.batch.rows.slice(from, rec.len(), obs_dim, meta.act_dim);
        let initial = rec.batch.priority.map(|p| &p[from..]);
        replay.restore(&rows, initial, state.as_ref())?;
        let to = at + rows.len() as u64;
        report.priorities_restored += to.min(kept.end).saturating_sub(at.max(kept.start));
    }
    report.rows_restored = replay.len() as u64;
    Ok(Some(Recovered {
        replay,
        streams: newest.into_iter().map(|(a, (_, s, q))| (a, s, q)).collect(),
        report,
        segments,
    }))
}

/// The records of the segment at `path`, in order, and where reading stopped short: (bytes
/// not read, why). A segment of another env spec is an error.
pub fn read(path: &Path, meta: &SegmentMeta) -> Result<SegmentRead, SegmentError> {
    // A device or a pipe under a segment's name would be read forever.
    let info = std::fs::metadata(path).map_err(io(path))?;
    if !info.is_file() {
        return Ok((Vec::new(), Some((0, "not a regular file".into()))));
    }
    let bytes = std::fs::read(path).map_err(io(path))?;
    read_segment(path, &bytes, meta)
}

/// A segment's records, and where reading stopped short: (bytes not read, why).
pub type SegmentRead = (Vec<OwnedRecord>, Option<(u64, String)>);

fn read_segment(
    path: &Path,
    bytes: &[u8],
    meta: &SegmentMeta,
) -> Result<SegmentRead, SegmentError> {
    use mcap::read::Options;
    let options = Options::IgnoreEndMagic | Options::ValidateChunkCrcs;
    let mut records = Vec::new();
    let stream = match mcap::MessageStream::new_with_options(bytes, options) {
        Ok(s) => s,
        Err(e) => return Ok((records, Some((bytes.len() as u64, e.to_string())))),
    };
    let mut checked_channel = None;
    for m in stream {
        let m = match m {
            Ok(m) => m,
            Err(e) => {
                let lost = (bytes.len() - whole_records_end(bytes)) as u64;
                return Ok((records, Some((lost, e.to_string()))));
            }
        };
        if m.channel.topic != TOPIC {
            continue;
        }
        if checked_channel != Some(m.channel.id) {
            check_channel(path, &m.channel.metadata, &m.channel.message_encoding, meta)?;
            checked_channel = Some(m.channel.id);
        }
        match OwnedRecord::decode(&m.data, meta.obs_dim, meta.act_dim) {
            Ok(r) => records.push(r),
            Err(why) => {
                let why = format!("message {} of the segment: {why}", records.len());
                return Ok((records, Some((m.data.len() as u64, why))));
            }
        }
    }
    Ok((records, None))
}

/// The offset just past the last whole record of an MCAP file (magic, then records of an
/// opcode u8, a length u64 and the body): where a file cut off by a crash stops being whole.
fn whole_records_end(bytes: &[u8]) -> usize {
    let mut at = mcap::MAGIC.len().min(bytes.len());
    while let Some(len) = bytes.get(at + 1..at + 9) {
        let len = u64::from_le_bytes(len.try_into().unwrap_or_default());
        match (at as u64 + 9).checked_add(len) {
            Some(end) if end <= bytes.len() as u64 => at = end as usize,
            _ => break,
        }
    }
    at
}

fn check_channel(
    path: &Path,
    channel: &BTreeMap<String, String>,
    encoding: &str,
    meta: &SegmentMeta,
) -> Result<(), SegmentError> {
    let theirs = (
        encoding,
        channel.get("obs_dim").map(String::as_str),
        channel.get("act_dim").map(String::as_str),
        channel.get("spec_hash").map(String::as_str),
    );
    let ours = meta.channel();
    let expected = (
        ENCODING,
        Some(&*ours["obs_dim"]),
        Some(&*ours["act_dim"]),
        Some(&*ours["spec_hash"]),
    );
    if theirs == expected {
        return Ok(());
    }
    let show = |t: (&str, Option<&str>, Option<&str>, Option<&str>)| {
        format!(
            "encoding {}, obs_dim {}, act_dim {}, spec hash {}",
            t.0,
            t.1.unwrap_or("?"),
            t.2.unwrap_or("?"),
            t.3.unwrap_or("?")
        )
    };
    Err(SegmentError::OtherRun {
        path: path.display().to_string(),
        what: show(theirs),
        expected: show(expected),
    })
}

fn read_priorities(
    path: &Path,
    cfg: &PrioritizedConfig,
) -> Result<Option<PriorityState>, FileError> {
    if !path.exists() {
        return Ok(None);
    }
    let mut f = tensor_file::load(path, PRIORITIES_FORMAT, VERSION)?;
    let alpha: f64 = f.meta("alpha")?;
    if alpha != cfg.alpha {
        return Err(f.invalid(format!(
            "written under alpha {alpha}; the config says {}",
            cfg.alpha
        )));
    }
    let (shape, scaled) = f.take("scaled")?;
    if shape.len() != 1 || scaled.iter().any(|p| !(p.is_finite() && *p >= 0.0)) {
        return Err(f.invalid(format!("scaled has shape {shape:?} or a value not ≥ 0")));
    }
    // New rows get the largest priority: NaN, an infinity or a value ≤ 0 would poison the tree.
    let max_priority: f64 = f.meta("max_priority")?;
    if !(max_priority.is_finite() && max_priority > 0.0) {
        return Err(f.invalid(format!(
            "max_priority = {max_priority} is not a positive number"
        )));
    }
    let first_key: u64 = f.meta("first_key")?;
    keys_in_range(first_key, scaled.len()).map_err(|why| f.invalid(why))?;
    Ok(Some(PriorityState {
        first_key,
        scaled,
        max_priority,
        sampled_batches: f.meta("sampled_batches")?,
    }))
}

fn write_priorities(path: &Path, s: &PriorityState, alpha: f64) -> Result<(), FileError> {
    let meta = [
        ("first_key".to_string(), s.first_key.to_string()),
        ("max_priority".to_string(), s.max_priority.to_string()),
        ("sampled_batches".to_string(), s.sampled_batches.to_string()),
        ("alpha".to_string(), alpha.to_string()),
    ];
    let t = [("scaled".to_string(), vec![s.scaled.len()], &s.scaled[..])];
    tensor_file::save(path, PRIORITIES_FORMAT, VERSION, &meta, &t)
}

/// What the writer has done (in `replay-stats.json`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PersistStats {
    /// Rows flushed to segments.
    pub persisted: u64,
    /// Rows taken but never written: the queue to the disk was full, or a write failed.
    pub not_persisted: u64,
    pub write_failures: u64,
    /// Bytes of the segments kept now, the rows they hold, and the bytes per row.
    pub disk_bytes: u64,
    pub rows_on_disk: u64,
    pub bytes_per_row: f64,
}

struct PersistMetrics {
    persisted: Counter,
    not_persisted: Counter,
    failures: Counter,
    queued: Gauge,
    disk: Gauge,
}

impl PersistMetrics {
    fn new(m: &Metrics) -> Self {
        Self {
            persisted: m.counter("apex_replay_persisted_total", "Transitions flushed to the replay's segments (they survive a crash).", &[]),
            not_persisted: m.counter("apex_replay_not_persisted_total", "Transitions taken but not written to segments: the disk queue was full or a write failed (they are in memory only).", &[]),
            failures: m.counter("apex_replay_segment_write_failures_total", "Segment or priorities writes that failed (disk full, permission, EIO); the writer goes on with a new segment after a pause.", &[]),
            queued: m.gauge("apex_replay_persist_queue_bytes", "Bytes of batches waiting for the disk.", &[]),
            disk: m.gauge("apex_replay_segment_bytes", "Bytes of the replay's segment files.", &[]),
        }
    }
}

enum Job {
    Batch {
        first_key: u64,
        rows: u64,
        data: Vec<u8>,
    },
    Priorities(PriorityState),
}

/// The replay server's side of persistence: hands batches to the writer thread without
/// waiting, or counts them as not persisted when its queue is full.
pub struct Persist {
    tx: Option<mpsc::Sender<Job>>,
    /// Buffers the writer is done with, to encode the next batches into (no allocation, no
    /// page faults per batch).
    spare: mpsc::Receiver<Vec<u8>>,
    thread: Option<std::thread::JoinHandle<()>>,
    queued: Arc<AtomicU64>,
    limit: u64,
    every: Duration,
    last_priorities: Instant,
    /// Rows kept in memory only since the queue last filled; `None` while it has room.
    behind: Option<u64>,
    buf: Vec<u8>,
    m: Arc<PersistMetrics>,
    disk: Arc<AtomicU64>,
    rows_on_disk: Arc<AtomicU64>,
}

impl Persist {
    /// Starts the writer in `dir` (created), going on from `recovered`'s segments when given.
    pub fn start(
        dir: &Path,
        cfg: &PersistConfig,
        replay: &PrioritizedConfig,
        meta: SegmentMeta,
        recovered: Option<&Recovered>,
        metrics: &Metrics,
    ) -> Result<Self, SegmentError> {
        cfg.validate()?;
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let m = Arc::new(PersistMetrics::new(metrics));
        let (tx, rx) = mpsc::channel();
        let (give_back, spare) = mpsc::channel();
        let queued = Arc::new(AtomicU64::new(0));
        let disk = Arc::new(AtomicU64::new(0));
        let rows_on_disk = Arc::new(AtomicU64::new(0));
        let closed: VecDeque<Closed> = recovered
            .map(|r| r.segments.to_vec())
            .unwrap_or_default()
            .into_iter()
            .map(|(rows, end_key, path)| Closed {
                rows,
                bytes: std::fs::metadata(&path).map_or(0, |m| m.len()),
                end_key,
                path,
            })
            .collect();
        let mut w = Writer {
            dir: dir.to_path_buf(),
            cfg: cfg.clone(),
            alpha: replay.alpha,
            capacity: replay.capacity as u64,
            meta,
            open: None,
            closed,
            newest_end: recovered.map_or(0, |r| r.replay.inserted()),
            retry_at: None,
            queued: queued.clone(),
            disk: disk.clone(),
            rows_on_disk: rows_on_disk.clone(),
            m: m.clone(),
            give_back,
        };
        let thread = std::thread::Builder::new()
            .name("segments".into())
            .spawn(move || w.run(rx))
            .map_err(io(dir))?;
        Ok(Self {
            tx: Some(tx),
            spare,
            thread: Some(thread),
            queued,
            limit: cfg.queue_bytes,
            every: Duration::from_secs_f64(cfg.priorities_every_s),
            last_priorities: Instant::now(),
            behind: None,
            buf: Vec::new(),
            m,
            disk,
            rows_on_disk,
        })
    }

    /// Queues a batch the replay took at `first_key`.
    pub fn append(&mut self, first_key: u64, b: &TransitionBatch) {
        let rows = b.rows.len() as u64;
        if self.buf.capacity() == 0
            && let Ok(spare) = self.spare.try_recv()
        {
            self.buf = spare;
        }
        let batch = *b;
        Record { first_key, batch }.encode(&mut self.buf);
        let (len, queued) = (self.buf.len() as u64, self.queued.load(Ordering::Relaxed));
        if queued + len > self.limit {
            self.m.not_persisted.inc(rows);
            if self.behind.is_none() {
                tracing::warn!(
                    queue_bytes = self.limit,
                    "the disk is behind: batches are kept in memory only until it catches up (counted in apex_replay_not_persisted_total)"
                );
            }
            *self.behind.get_or_insert(0) += rows;
            return;
        }
        // Caught up only once the queue is half empty: a queue that hovers at its limit would
        // log at every batch.
        if queued <= self.limit / 2
            && let Some(n) = self.behind.take()
        {
            tracing::info!(
                not_persisted = n,
                "the disk caught up: batches are persisted again"
            );
        }
        self.queued.fetch_add(len, Ordering::Relaxed);
        let data = std::mem::take(&mut self.buf);
        let job = Job::Batch {
            first_key,
            rows,
            data,
        };
        if !self.send(job) {
            self.m.not_persisted.inc(rows);
        }
    }

    /// Whether the priorities file is due.
    pub fn priorities_due(&self) -> bool {
        self.last_priorities.elapsed() >= self.every
    }

    pub fn priorities(&mut self, state: PriorityState) {
        self.last_priorities = Instant::now();
        // A stopped writer was said once; the next recovery finds the older priorities.
        let _ = self.send(Job::Priorities(state));
    }

    /// Hands `job` to the writer; `false` when it has stopped.
    fn send(&mut self, job: Job) -> bool {
        // The writer ends only when this side is dropped; a panic there is a bug, logged once.
        let Some(tx) = &self.tx else {
            return false;
        };
        if tx.send(job).is_err() {
            tracing::error!("the segment writer has stopped: nothing more is persisted");
            self.tx = None;
            return false;
        }
        true
    }

    /// Writes `state`, closes the open segment and waits for the writer to finish.
    pub fn close(mut self, state: PriorityState) -> PersistStats {
        self.priorities(state);
        self.tx = None;
        if let Some(t) = self.thread.take()
            && t.join().is_err()
        {
            tracing::error!("the segment writer panicked");
        }
        self.stats()
    }

    pub fn stats(&self) -> PersistStats {
        let persisted = self.m.persisted.get();
        let disk_bytes = self.disk.load(Ordering::Relaxed);
        let rows_on_disk = self.rows_on_disk.load(Ordering::Relaxed);
        PersistStats {
            persisted,
            not_persisted: self.m.not_persisted.get(),
            write_failures: self.m.failures.get(),
            disk_bytes,
            rows_on_disk,
            bytes_per_row: disk_bytes as f64 / rows_on_disk.max(1) as f64,
        }
    }
}

impl Drop for Persist {
    fn drop(&mut self) {
        self.tx = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[derive(Clone)]
struct Closed {
    rows: u64,
    end_key: u64,
    bytes: u64,
    path: PathBuf,
}

struct Open {
    w: mcap::Writer<BufWriter<File>>,
    /// The same file, for `fsync`.
    file: File,
    channel: u16,
    end_key: u64,
    rows: u64,
    /// Rows written since the last flush.
    unflushed: u64,
    messages: u32,
    path: PathBuf,
}

/// The writer thread: appends, flushes on its clock, rotates and removes segments.
struct Writer {
    dir: PathBuf,
    cfg: PersistConfig,
    alpha: f64,
    capacity: u64,
    meta: SegmentMeta,
    open: Option<Open>,
    closed: VecDeque<Closed>,
    /// One past the newest key taken.
    newest_end: u64,
    /// After a failed write: no new segment before this.
    retry_at: Option<Instant>,
    queued: Arc<AtomicU64>,
    disk: Arc<AtomicU64>,
    rows_on_disk: Arc<AtomicU64>,
    m: Arc<PersistMetrics>,
    give_back: mpsc::Sender<Vec<u8>>,
}

impl Writer {
    fn run(&mut self, rx: mpsc::Receiver<Job>) {
        // The recovered segments' bytes count from the start, not from the first flush (which
        // a full disk may hold off for long).
        self.account();
        let every = Duration::from_secs_f64(self.cfg.flush_every_s);
        let mut last_flush = Instant::now();
        loop {
            let wait = every.saturating_sub(last_flush.elapsed());
            match rx.recv_timeout(wait) {
                Ok(Job::Batch {
                    first_key,
                    rows,
                    data,
                }) => {
                    self.queued.fetch_sub(data.len() as u64, Ordering::Relaxed);
                    self.m
                        .queued
                        .set(self.queued.load(Ordering::Relaxed) as f64);
                    self.newest_end = first_key + rows;
                    if let Err(e) = self.append(first_key, rows, &data) {
                        self.failed("segment write", &e);
                    }
                    let _ = self.give_back.send(data);
                }
                Ok(Job::Priorities(s)) => {
                    let path = self.dir.join(PRIORITIES);
                    if let Err(e) = write_priorities(&path, &s, self.alpha) {
                        self.m.failures.inc(1);
                        tracing::warn!(error = %e, "replay priorities not written; retried at the next interval");
                    }
                }
                Err(mpsc::RecvTimeoutError::Timeout) => {}
                Err(mpsc::RecvTimeoutError::Disconnected) => break,
            }
            if last_flush.elapsed() >= every {
                last_flush = Instant::now();
                if let Err(e) = self.flush() {
                    self.failed("segment flush", &e);
                }
            }
        }
        if let Err(e) = self.close_open() {
            self.failed("segment close", &e);
        }
    }

    fn append(&mut self, first_key: u64, rows: u64, data: &[u8]) -> Result<(), String> {
        if self
            .open
            .as_ref()
            .is_some_and(|o| o.rows >= self.cfg.segment_rows)
            && let Err(e) = self.close_open()
        {
            self.m.not_persisted.inc(rows);
            return Err(e);
        }
        if self.open.is_none() {
            if self.retry_at.is_some_and(|t| Instant::now() < t) {
                self.m.not_persisted.inc(rows);
                return Ok(());
            }
            self.retry_at = None;
            match self.create(first_key) {
                Ok(o) => self.open = Some(o),
                Err(e) => {
                    self.m.not_persisted.inc(rows);
                    return Err(e);
                }
            }
        }
        let Some(o) = self.open.as_mut() else {
            return Ok(());
        };
        let time = SystemTime::now()
            .duration_since(SystemTime::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as u64);
        let header = MessageHeader {
            channel_id: o.channel,
            sequence: o.messages,
            log_time: time,
            publish_time: time,
        };
        // Counted before the write: a failure below loses them.
        (o.rows, o.unflushed, o.messages) = (o.rows + rows, o.unflushed + rows, o.messages + 1);
        o.end_key = first_key + rows;
        o.w.write_to_known_channel(&header, data)
            .map_err(|e| e.to_string())
    }

    fn create(&mut self, first_key: u64) -> Result<Open, String> {
        let path = self.dir.join(segment_name(first_key));
        // Only a segment with no readable row can have this name already (a replay killed
        // before its newest segment's first flush: recovery lists it, 0 rows ending here).
        // Its entry goes with its bytes: left, its eviction would delete the new rows' file.
        self.closed.retain(|c| c.path != path);
        let file = File::create(&path).map_err(|e| format!("{}: {e}", path.display()))?;
        // The new segment's name, durable before its first flush says its rows are.
        apex_proto::fsync(&self.dir).map_err(|e| format!("{}: {e}", self.dir.display()))?;
        let sync = file.try_clone().map_err(|e| e.to_string())?;
        let options = self
            .cfg
            .compression
            .options(WriteOptions::new())
            .profile("apex-replay")
            .library(concat!("apex ", env!("CARGO_PKG_VERSION")))
            .chunk_size(Some(4 << 20));
        let mut w = options
            .create(BufWriter::new(file))
            .map_err(|e| e.to_string())?;
        let schema = w
            .add_schema(SCHEMA, SCHEMA_ENCODING, LAYOUT.as_bytes())
            .map_err(|e| e.to_string())?;
        let channel = w
            .add_channel(schema, TOPIC, ENCODING, &self.meta.channel())
            .map_err(|e| e.to_string())?;
        Ok(Open {
            w,
            file: sync,
            channel,
            end_key: first_key,
            rows: 0,
            unflushed: 0,
            messages: 0,
            path,
        })
    }

    /// Closes the open chunk and syncs it: its rows now survive a crash.
    fn flush(&mut self) -> Result<(), String> {
        let Some(o) = self.open.as_mut().filter(|o| o.unflushed > 0) else {
            return Ok(());
        };
        o.w.flush().map_err(|e| e.to_string())?;
        o.file.sync_data().map_err(|e| e.to_string())?;
        self.m.persisted.inc(o.unflushed);
        o.unflushed = 0;
        self.account();
        Ok(())
    }

    /// Finishes the open segment (summary and indexes), then removes what eviction passed.
    fn close_open(&mut self) -> Result<(), String> {
        let Some(mut o) = self.open.take() else {
            return Ok(());
        };
        let closed = Closed {
            rows: o.rows,
            end_key: o.end_key,
            bytes: 0,
            path: o.path.clone(),
        };
        self.closed.push_back(closed);
        let finished = o.w.finish().map_err(|e| e.to_string());
        drop(o.w);
        if let Err(e) = finished.and_then(|_| o.file.sync_data().map_err(|e| e.to_string())) {
            // Its rows since the last flush did not reach the disk.
            self.m.not_persisted.inc(o.unflushed);
            return Err(e);
        }
        self.m.persisted.inc(o.unflushed);
        self.account();
        Ok(())
    }

    /// Removes segments FIFO eviction has passed and counts the bytes kept.
    fn account(&mut self) {
        while let Some(c) = self.closed.front()
            && c.end_key.saturating_add(self.capacity) <= self.newest_end
        {
            if let Err(e) = std::fs::remove_file(&c.path) {
                tracing::warn!(path = %c.path.display(), error = %e, "an evicted segment was not removed");
            }
            self.closed.pop_front();
        }
        for c in self.closed.iter_mut().filter(|c| c.bytes == 0) {
            c.bytes = std::fs::metadata(&c.path).map_or(0, |m| m.len());
        }
        let open = self.open.as_ref();
        let open_bytes = open
            .and_then(|o| std::fs::metadata(&o.path).ok())
            .map_or(0, |m| m.len());
        let total = self.closed.iter().map(|c| c.bytes).sum::<u64>() + open_bytes;
        let rows = self.closed.iter().map(|c| c.rows).sum::<u64>() + open.map_or(0, |o| o.rows);
        self.disk.store(total, Ordering::Relaxed);
        self.rows_on_disk.store(rows, Ordering::Relaxed);
        self.m.disk.set(total as f64);
    }

    /// A write failed: the open segment is given up (what it flushed stays readable), and a
    /// new one starts after a pause.
    fn failed(&mut self, what: &str, e: &str) {
        self.m.failures.inc(1);
        if let Some(o) = self.open.take() {
            self.m.not_persisted.inc(o.unflushed);
            self.closed.push_back(Closed {
                rows: o.rows,
                end_key: o.end_key,
                bytes: 0,
                path: o.path,
            });
            // Dropping the writer tries to finish the file; on a failing disk that fails too.
            drop(o.w);
        }
        self.retry_at = Some(Instant::now() + RETRY_AFTER);
        tracing::warn!(
            error = e,
            retry_s = RETRY_AFTER.as_secs(),
            "replay {what} failed: training goes on, the transitions meanwhile are in memory only"
        );
    }
}

#[cfg(test)]
mod tests;
