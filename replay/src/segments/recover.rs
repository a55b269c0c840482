//! Reading segments back: [`recover`] rebuilds a replay from them, [`read`] reads one.

use super::*;
use crate::{PrioritizedConfig, PrioritizedReplay, PriorityState};
use apex_proto::tensor_file::{self, FileError};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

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
    pub(super) segments: Vec<(u64, u64, PathBuf)>,
}

/// Where one record lies and what keys it holds, from [`recover`]'s first pass.
#[derive(Clone, Copy)]
struct Placed {
    segment: usize,
    /// Its place among the segment's records.
    index: usize,
    first_key: u64,
    len: u64,
}

/// Rebuilds the replay of `cfg` from the segments in `dir` (see the module docs); `None` when
/// there are none.
///
/// Two passes, so that it needs the replay's memory and one segment's, not twice the replay's:
/// the first reads every segment for its keys alone (which records form the newest unbroken
/// run, which of them the newest `capacity` keys keep), then the replay is allocated (refused
/// up front with the numbers when it would not fit) and the second reads the kept segments
/// again, one at a time, restoring their rows as they are decoded.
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
    let mut chain: Vec<Placed> = Vec::new();
    let mut newest: BTreeMap<u32, (u64, u32, u64)> = BTreeMap::new();
    let mut segments = Vec::new();
    for (segment, (first, path)) in files.iter().enumerate() {
        let (records, damage) = read(path, meta)?;
        report.segments += 1;
        let mut end = *first;
        for (index, r) in records.into_iter().enumerate() {
            let len = r.len() as u64;
            report.rows_read += len;
            let ordered = chain
                .last()
                .is_none_or(|p| p.first_key + p.len <= r.first_key);
            if !ordered {
                report.rows_overlapped += chain.iter().map(|c| c.len).sum::<u64>();
                chain.clear();
            }
            let at = newest.entry(r.actor).or_default();
            if r.first_key >= at.0 {
                *at = (r.first_key, r.stream, r.seq);
            }
            end = r.first_key + len;
            chain.push(Placed {
                segment,
                index,
                first_key: r.first_key,
                len,
            });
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
    let end = chain.last().map_or(0, |r| r.first_key + r.len);
    let start = chain.first().map_or(0, |r| r.first_key);
    let window = end.saturating_sub(cfg.capacity as u64);
    let keep_from = start.max(window);
    report.keys_before_oldest = start.saturating_sub(window);
    let (obs_dim, act_dim) = (meta.obs_dim, meta.act_dim);
    let mut replay =
        PrioritizedReplay::resumed(cfg.clone(), obs_dim, act_dim, keep_from, state.as_ref())?;
    let kept = state
        .as_ref()
        .map_or(0..0, |s| s.first_key..s.first_key + s.scaled.len() as u64);
    let keep: Vec<Placed> = chain
        .into_iter()
        .filter(|r| r.first_key + r.len > keep_from)
        .collect();
    let mut next = keep.iter().peekable();
    while let Some(&&Placed { segment, .. }) = next.peek() {
        let path = &files[segment].1;
        // The first pass read these records from this file; the writer has not started, so a
        // record that is not where it was means someone else changed the file meanwhile.
        let (records, _) = read(path, meta)?;
        while let Some(want) = next.next_if(|r| r.segment == segment) {
            let r = match records.get(want.index) {
                Some(r) if r.first_key == want.first_key && r.len() as u64 == want.len => r,
                _ => {
                    return Err(SegmentError::Changed {
                        path: path.display().to_string(),
                        key: want.first_key,
                    });
                }
            };
            // Only the rows from `keep_from` on, of the record that straddles it.
            let (rec, from) = (r.record(), keep_from.saturating_sub(r.first_key) as usize);
            let at = r.first_key + from as u64;
            if at > replay.inserted() {
                report.keys_missing += at - replay.inserted();
                replay.restore_gap(at - replay.inserted());
            }
            let rows = rec.batch.rows.slice(from, rec.len(), obs_dim, act_dim);
            let initial = rec.batch.priority.map(|p| &p[from..]);
            replay.restore(&rows, initial, state.as_ref())?;
            let to = at + rows.len() as u64;
            report.priorities_restored += to.min(kept.end).saturating_sub(at.max(kept.start));
        }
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

pub(super) fn read_segment(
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
pub(super) fn whole_records_end(bytes: &[u8]) -> usize {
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
